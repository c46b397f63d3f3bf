"""Service test helpers: scenes as wire dicts, a test dynamics model, service processes and
in-thread uvicorn servers, a Zenoh client session, metrics parsing."""

from __future__ import annotations

import importlib
import json
import multiprocessing as mp
import re
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import httpx
import torch
import uvicorn
from torch import Tensor

from sqpd.client import codec
from sqpd.client.schema import ModelInfo
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.service.app import create_app
from sqpd.service.core import ModelCore
from sqpd.service.engine import CoreFactory
from sqpd.service.settings import Settings


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def scene_objects(count: int, seed: int, penetrating: bool = True) -> list[dict[str, Any]]:
    """One seeded random tabletop scene of ``count`` objects as wire dicts."""
    spec = SceneSpec(
        min_objects=count, max_objects=count, penetration=(0.002, 0.02) if penetrating else None
    )
    batch = random_scenes(1, spec, seed, dtype=torch.float64)
    return [
        {
            "shape": {
                "size": batch.sizes[0, i].tolist(),
                "exponents": batch.exponents[0, i].tolist(),
            },
            "pose": {
                "position": batch.positions[0, i].tolist(),
                "orientation": batch.quaternions[0, i].tolist(),
            },
        }
        for i in range(count)
    ]


class NearestObjectDynamics:
    """A test double of the dynamics network: the object nearest the push start moves the full
    push distance along the push; the others stay (so repulsion has work to do)."""

    info = ModelInfo(
        name="dynamics",
        loaded=True,
        version="test-nearest-0",
        architecture="test double: moves the object nearest the pusher 0.1 m along the push",
    )

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        distance = (scene.positions[..., :2] - push_start[:, None, :2]).norm(dim=-1)
        distance = distance.masked_fill(~scene.mask, float("inf"))
        nearest = distance.argmin(dim=1)
        moved = torch.zeros_like(scene.mask)
        moved[torch.arange(scene.num_scenes), nearest] = True
        shift = 0.1 * push_direction[:, None, :] * moved[..., None]
        return scene.positions + shift, scene.quaternions


def fake_dynamics_core(settings: Settings) -> ModelCore:
    """A core with the settings' repulsion, :class:`NearestObjectDynamics` and no recognition."""
    return ModelCore(
        settings.repulsion,
        measurement=settings.measurement,
        table_z=settings.table_z,
        dynamics=NearestObjectDynamics(),
        infos=[NearestObjectDynamics.info],
        missing={"recognition": "this test core has no recognition model"},
    )


def _resolve(path: str | None) -> CoreFactory | None:
    if path is None:
        return None
    module, _, name = path.partition(":")
    factory: CoreFactory = getattr(importlib.import_module(module), name)
    return factory


def run_service(settings_json: str, factory: str | None) -> None:
    """Process target (spawn): uvicorn + Zenoh on ``Settings(**json)``."""
    torch.set_num_threads(1)
    settings = Settings.model_validate_json(settings_json)
    app = create_app(settings, _resolve(factory))
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning")


def run_router(endpoint: str) -> None:
    """Process target (spawn): a Zenoh session in router mode standing in for zenohd."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session: Any = zenoh.open(conf)
    try:
        while True:
            time.sleep(1)
    finally:
        session.close()


def wait_ready(url: str, timeout: float = 90.0, process: Any = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and not process.is_alive():
            raise RuntimeError(f"service process exited with {process.exitcode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{url} not ready within {timeout} s")


class ServiceProcess:
    """The service in a spawned process (uvicorn + Zenoh), like ``sqpd serve``."""

    def __init__(self, settings: Settings, factory: str | None = None) -> None:
        self.settings = settings
        self.url = f"http://127.0.0.1:{settings.port}"
        ctx = mp.get_context("spawn")
        data = json.loads(settings.model_dump_json())
        if settings.auth_token is not None:  # dumped masked: hand the process the real one
            data["auth_token"] = settings.auth_token.get_secret_value()
        self.process = ctx.Process(
            target=run_service, args=(json.dumps(data), factory), daemon=True
        )

    def start(self) -> ServiceProcess:
        self.process.start()
        return self

    def wait(self) -> ServiceProcess:
        wait_ready(self.url, process=self.process)
        return self

    def stop(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(10)
        if self.process.is_alive():  # pragma: no cover
            self.process.kill()
            self.process.join(5)


class ThreadServer:
    """A real uvicorn on 127.0.0.1 in a thread of the test process (for injected cores)."""

    def __init__(self, settings: Settings, factory: CoreFactory | None = None) -> None:
        self.app = create_app(settings, factory)
        self.url = f"http://127.0.0.1:{settings.port}"
        config = uvicorn.Config(
            self.app, host="127.0.0.1", port=settings.port, log_level="warning", lifespan="on"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ThreadServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(15)


def zenoh_session(mode: str, endpoints: list[str]) -> Any:
    """A Zenoh session of the test (the client side), connecting to ``endpoints``."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def zenoh_call(
    session: Any, key: str, payload: Any, timeout: float = 20.0, token: str | None = None
) -> tuple[bool, Any]:
    """One query (carrying ``token`` as its attachment when given); (True, response) for a
    reply, (False, error body) for an error reply."""
    data = payload if isinstance(payload, bytes) else codec.encode(payload, codec.MSGPACK)
    replies = list(session.get(key, payload=data, timeout=timeout, attachment=token))
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    reply = replies[0]
    if reply.ok is not None:
        return True, codec.decode(reply.ok.payload.to_bytes())
    return False, codec.decode(reply.err.payload.to_bytes())


def metric(text: str, name: str, labels: str = "") -> float:
    """The value of a Prometheus sample ``name{labels}`` (0 when absent)."""
    pattern = re.escape(name) + (r"\{" + re.escape(labels) + r"\}" if labels else "") + r" (\S+)"
    found = re.search(r"^" + pattern + r"$", text, flags=re.MULTILINE)
    return float(found.group(1)) if found else 0.0


def post(
    client: httpx.Client,
    url: str,
    body: Any,
    media: str = codec.JSON,
    accept: str | None = None,
) -> tuple[int, Any]:
    """POST ``body`` encoded as ``media``; (status, decoded answer)."""
    data = body if isinstance(body, bytes) else codec.encode(body, media)
    response = client.post(
        url, content=data, headers={"content-type": media, "accept": accept or media}
    )
    kind = response.headers.get("content-type", codec.JSON)
    return response.status_code, codec.decode(response.content, kind)


Json = dict[str, Any]
Poll = Callable[[], bool]
