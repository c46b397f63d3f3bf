"""Service settings (pydantic-settings): environment variables ``SQPD_*``, nested with ``__``.

Examples: ``SQPD_PORT=8080``, ``SQPD_MAX_DELAY_MS=2``, ``SQPD_ZENOH_MODE=client``,
``SQPD_ZENOH_CONNECT='["tcp/router:7447"]'``, ``SQPD_REPULSION__MAX_ITERATIONS=100``,
``SQPD_MEASUREMENT__VOXEL_SIZE=0.002``,
``SQPD_AUTH_TOKEN=...``. Units: metres, seconds or milliseconds as named.

On Zenoh, ``auth_token`` is carried as the query's attachment (see
:mod:`sqpd.client.zenoh_auth`); the session's ``transport/link/rx/max_message_size`` is set from
``max_body_bytes``, and ``zenoh_queue_size`` / ``zenoh_queue_bytes`` bound what waits.

Zenoh TLS and access control are session/router configuration, not settings of this service:
point ``zenoh_config_file`` at a Zenoh JSON5 configuration (``transport/link/tls``,
``access_control``) and use ``tls/`` endpoints; the explicit endpoint settings are applied on
top of that file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from sqpd.client.plan_schema import MAX_PLAN_CANDIDATES, MAX_PLAN_HORIZON
from sqpd.client.schema import (
    DEFAULT_SEGMENTER,
    MAX_OBJECTS,
    MAX_POINTS,
    MAX_PUSHES,
    WORKSPACE_MAX,
    SegmenterName,
)
from sqpd.models.configs import RepulsionConfig
from sqpd.models.measurement import PenetrationMeasure


class Settings(BaseSettings):
    """Everything ``sqpd serve`` can be told; every field is also ``SQPD_<NAME>``."""

    model_config = SettingsConfigDict(
        env_prefix="SQPD_", env_nested_delimiter="__", extra="forbid", validate_default=True
    )

    # HTTP
    host: str = Field(default="127.0.0.1", description="HTTP bind address")
    port: int = Field(default=8000, ge=0, le=65535, description="HTTP port")
    auth_token: SecretStr | None = Field(
        default=None,
        description="bearer token required on /v1/* (HTTP) and on every Zenoh query and "
        "stream scene (its attachment) when set",
    )
    insecure: bool = Field(
        default=False,
        description="serve beyond loopback (HTTP bind address, Zenoh endpoints) without a "
        "token; sqpd serve refuses that otherwise",
    )
    max_body_bytes: int = Field(
        default=16 * 1024 * 1024, gt=0, description="request body cap, bytes (413 beyond it)"
    )

    # Models
    models_dir: Path | None = Field(
        default=None, description="folder with the checkpoints; the bundled models when unset"
    )
    torch_threads: int = Field(
        default=1,
        ge=1,
        description="torch intra-op threads for the model core (the compiled repulsion and "
        "measurement kernels take NUMBA_NUM_THREADS from the environment: all cores by "
        "default; set it to 1 for one-thread replicas)",
    )

    # Micro-batcher
    max_batch_size: int = Field(default=32, ge=1, description="requests per model call")
    max_delay_ms: float = Field(
        default=0.0, ge=0, description="how long a batch waits for more requests, from the first"
    )
    queue_size: int = Field(default=256, ge=1, description="queued requests; beyond it 503")
    request_timeout_s: float = Field(
        default=30.0,
        gt=0,
        description="request deadline, seconds from arrival (HTTP and Zenoh): past it a queued "
        "request is dropped unrun, a running one stops between steps, and the caller gets 504 "
        "timeout",
    )
    watchdog_grace_s: float = Field(
        default=2.0,
        ge=0,
        description="/readyz answers 503 while the model worker is still in one model call this "
        "many seconds after the deadline of its requests (work stops between steps at the "
        "deadline; a longer overrun means the worker is stuck)",
    )

    # Request limits and defaults
    max_points: int = Field(default=MAX_POINTS, ge=1, le=MAX_POINTS, description="points per cloud")
    max_objects: int = Field(
        default=MAX_OBJECTS, ge=1, le=MAX_OBJECTS, description="objects per scene"
    )
    max_pushes: int = Field(
        default=MAX_PUSHES, ge=1, le=MAX_PUSHES, description="pushes per rollout"
    )
    max_work: float = Field(
        default=4e8,
        gt=0,
        description="work budget of one request, voxel pairs: steps × Σ object voxels at the "
        "measurement's voxel size × (objects − 1) (sqpd.service.budget); beyond it 422 "
        "work_budget, before the model runs",
    )
    max_plan_candidates: int = Field(
        default=3000,
        ge=1,
        le=MAX_PLAN_CANDIDATES,
        description="candidate sequences one plan may roll out, candidates × (1 + "
        "cem_iterations); beyond it 422 plan_budget",
    )
    max_plan_horizon: int = Field(
        default=5, ge=1, le=MAX_PLAN_HORIZON, description="pushes per plan candidate"
    )
    table_z: float | None = Field(
        default=None,
        ge=-WORKSPACE_MAX,
        le=WORKSPACE_MAX,
        allow_inf_nan=False,
        description="table-top height when a request omits it, m; unset: inferred per "
        "request from its objects or cloud (sqpd.service.table_height), with a warning",
    )
    repulsion: RepulsionConfig = Field(
        default_factory=RepulsionConfig,
        description="the repulsion module's settings (sqpd.models.repulsion.RepulsionConfig: "
        "voxel_size, step_weight, balance, tolerance, max_iterations, max_translation_step, "
        "max_rotation_step, distance); β comes from the models folder's repulsion checkpoint",
    )
    measurement: PenetrationMeasure = Field(
        default_factory=PenetrationMeasure,
        description="how reported penetration figures are measured "
        "(sqpd.models.measurement.PenetrationMeasure: voxel_size, distance); the default is "
        "the one sqpd eval uses",
    )
    segmenter: SegmenterName = Field(
        default=DEFAULT_SEGMENTER,
        description="R-path segmenter for requests that name none (models/EVALUATION.md "
        "compares them)",
    )

    # Zenoh
    zenoh_enabled: bool = Field(default=True, description="serve the Zenoh queryables and stream")
    zenoh_mode: Literal["peer", "client"] = Field(default="peer", description="Zenoh session mode")
    zenoh_listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Zenoh listen endpoints (peer mode; loopback by default)",
    )
    zenoh_connect: list[str] = Field(
        default_factory=list, description="Zenoh connect endpoints (the router in client mode)"
    )
    zenoh_prefix: str = Field(default="sqpd/v1", min_length=1, description="key-expression prefix")
    zenoh_multicast_scouting: bool = Field(default=False, description="multicast scouting (off)")
    zenoh_config_file: Path | None = Field(
        default=None, description="Zenoh JSON5 config (TLS, access control) applied first"
    )
    zenoh_link_lease_ms: int | None = Field(
        default=None,
        ge=100,
        description="Zenoh link lease, ms: a peer silent this long is dropped "
        "(transport/link/tx/lease); Zenoh's 10 000 when unset, 2 000 for a replica",
    )
    replica_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_.-]+$",
        description="serve as one replica of several (sqpd.service.replica): complete "
        "queryables on <prefix>/<op> and <prefix>/replica/<id>/<op>, a liveliness token "
        "<prefix>/replica/<id>, a 2 s link lease unless zenoh_link_lease_ms is set",
    )
    zenoh_workers: int = Field(
        default=4, ge=1, description="threads decoding and replying to queries"
    )
    zenoh_queue_size: int = Field(
        default=64,
        ge=1,
        description="Zenoh queries and stream scenes in flight (arrived, not yet answered); "
        "beyond it an 'overloaded' error reply (503)",
    )
    zenoh_queue_bytes: int = Field(
        default=64 * 1024 * 1024,
        gt=0,
        description="payload bytes of the Zenoh queries and scenes in flight; beyond it an "
        "'overloaded' error reply (503)",
    )
