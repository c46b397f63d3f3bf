"""``sqpd demo``: live MuJoCo pushes predicted through the service, with and without repulsion.

The demo simulates fresh single pushes with the MuJoCo simulator (2–4 objects of the test
split's "unknown" sizes), chosen so that most make the pushed object meet a neighbour
(:mod:`sqpd.service.demo.selection`), asks the service's ``predict`` for each (GT path: the true
objects before the push are given; one answer holds the poses without and with repulsion), and
compares both against the simulated truth. It prints the Table 4.1 layout (position error in cm,
box orientation error in degrees, penetration ratio in percent; a prediction row worse than "no
motion" is marked), writes one PNG per scene (:mod:`sqpd.service.demo.figures`; in
``sqpd_demo/`` by default) and, when asked, the table as JSON and a rerun recording
(:mod:`sqpd.service.demo.rerun`).

The service is, by default, started in this process on the bundled models or ``models``
(:class:`~sqpd.service.inprocess.InProcessService`) and asked over HTTP; ``url`` names a running
service (HTTP), ``zenoh_connect`` the Zenoh endpoints of one (its peer listener, or a router in
client mode). World frame = robot base frame; metres, radians, quaternions (x, y, z, w).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TypeAlias

import numpy as np
import torch
from torch import Tensor

from sqpd.client.http import SqpdClient, SqpdError
from sqpd.client.schema import PredictResponse
from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.models.evaluation.tables import (
    MetricTable,
    aggregate_by_object_count,
    to_json,
    to_markdown,
)
from sqpd.models.measurement import MEASUREMENT
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.service.demo.scene import DemoScene, Poses
from sqpd.service.demo.selection import (
    CANDIDATES,
    REACH,
    contact_travel,
    meets_neighbour,
    simulate_scenes,
)

if TYPE_CHECKING:
    from sqpd.client.zenoh_client import ZenohClient

#: A client of the service: HTTP or Zenoh (both have ``predict`` and ``models``).
ServiceClient: TypeAlias = "SqpdClient | ZenohClient"
#: The table's rows: (label, stage of :class:`DemoScene`).
ROWS = (("no motion", "before"), ("w/o repulsion", "predicted"), ("with repulsion", "repulsed"))


@dataclass(frozen=True)
class DemoOptions:
    """What ``sqpd demo`` is told (see ``sqpd demo --help``).

    Attributes:
        scenes: how many pushes to simulate and predict.
        seed: seed of the simulated scenes.
        models: models folder of the in-process service (None: the bundled models).
        out_dir: folder for the PNGs (created when missing; ``sqpd_demo`` in the current folder by
            default).
        json_path: where to write the table as JSON (None: nowhere).
        rerun_path: where to write a rerun recording (None: nowhere; needs the extra ``viz``).
        url: a running service's base URL (HTTP); no in-process service then.
        token: bearer token for ``url``.
        zenoh_connect: Zenoh endpoints of a running service; no in-process service then.
        zenoh_mode: ``"peer"`` (the service's listener) or ``"client"`` (a router).
        zenoh_prefix: the service's key prefix.
        concurrency: requests in flight at once.
    """

    scenes: int = 24
    seed: int = 0
    models: Path | None = None
    out_dir: Path = Path("sqpd_demo")
    json_path: Path | None = None
    rerun_path: Path | None = None
    url: str | None = None
    token: str | None = None
    zenoh_connect: tuple[str, ...] = ()
    zenoh_mode: Literal["peer", "client"] = "peer"
    zenoh_prefix: str = "sqpd/v1"
    concurrency: int = 8

    def check(self) -> None:
        """Raise ValueError (FileNotFoundError for a models folder) on contradictory options."""
        if self.scenes < 1:
            raise ValueError(f"--scenes must be >= 1, got {self.scenes}")
        if self.concurrency < 1:
            raise ValueError(f"concurrency must be >= 1, got {self.concurrency}")
        if self.url is not None and self.zenoh_connect:
            raise ValueError("give --url or --zenoh-connect, not both")
        remote = self.url is not None or bool(self.zenoh_connect)
        if remote and self.models is not None:
            raise ValueError("--models applies to the in-process service only (no --url/--zenoh)")
        if self.models is not None and not (self.models / "dynamics.json").exists():
            raise FileNotFoundError(f"no dynamics checkpoint (dynamics.json) in {self.models}")
        if self.out_dir.suffix == ".json":
            raise ValueError(f"--out is the PNG folder; write the table with --json {self.out_dir}")


@contextmanager
def open_service(options: DemoOptions) -> Iterator[tuple[ServiceClient, str]]:
    """A client of the service the options name, and where the service is, in words."""
    with ExitStack() as stack:
        if options.zenoh_connect:
            from sqpd.client.zenoh_client import ZenohClient

            zenoh = ZenohClient(options.zenoh_connect, mode=options.zenoh_mode,
                                prefix=options.zenoh_prefix)  # fmt: skip
            stack.enter_context(zenoh)
            endpoints = ", ".join(options.zenoh_connect)
            yield zenoh, f"Zenoh {options.zenoh_mode} {endpoints} ({options.zenoh_prefix})"
            return
        url, token, where = options.url, options.token, "running service"
        if url is None:
            from sqpd.service.inprocess import InProcessService
            from sqpd.service.settings import Settings

            settings = Settings(models_dir=options.models, zenoh_enabled=False)
            folder = options.models if options.models is not None else "the bundled models"
            print(f"starting the service in this process on {folder} ...", flush=True)
            service = stack.enter_context(InProcessService(settings))
            url, where = service.url, "in-process service"
            secret = settings.auth_token
            token = secret.get_secret_value() if secret is not None else None
        http = stack.enter_context(SqpdClient(url, token=token))
        yield http, f"{where} {url}"


def predict_scenes(
    client: ServiceClient, scenes: Sequence[DemoScene], concurrency: int
) -> list[PredictResponse]:
    """One ``predict`` request per scene (GT path, repulsion on), up to ``concurrency`` at once;
    answers in the order of ``scenes``."""

    def ask(scene: DemoScene) -> PredictResponse:
        push = (scene.push_start.tolist(), scene.push_direction.tolist())
        return client.predict(
            objects=scene.wire_objects(), push=push, table_z=TABLE_Z, repulsion=True
        )

    with ThreadPoolExecutor(max_workers=min(concurrency, len(scenes))) as pool:
        return list(pool.map(ask, scenes))


def scene_batch(scenes: Sequence[DemoScene], stage: str) -> SceneBatch:
    """The scenes at one stage (``before``, ``predicted``, ``repulsed``, ``truth``) as a float64
    :class:`SceneBatch`."""
    lists = []
    for scene in scenes:
        poses: Poses | None = getattr(scene, stage)
        if poses is None:
            raise ValueError(f"scene {scene.index} has no {stage} poses")
        arrays = (scene.sizes, scene.exponents, poses.positions, poses.quaternions)
        lists.append(
            SceneObjects(*(torch.from_numpy(np.asarray(a, dtype=np.float64)) for a in arrays))
        )
    return SceneBatch.from_list(lists, dtype=torch.float64)


def _note(values: dict[str, Tensor], k: int) -> str:
    yaw = float(values["orientation_error"][k])
    yaw_text = "–" if math.isnan(yaw) else f"{yaw:.1f}°"
    return (
        f"pos. {float(values['position_error'][k]):.2f} cm, box yaw {yaw_text}, "
        f"pen. {float(values['penetration_ratio'][k]):.2f} %"
    )


def _figure_notes(rows: dict[str, dict[str, Tensor]], k: int, scene: DemoScene) -> list[str]:
    moved = np.linalg.norm(scene.truth.positions[:, :2] - scene.before.positions[:, :2], axis=1)
    travel = contact_travel(scene)
    if math.isfinite(travel):
        meets = f"meets a neighbour after {100 * travel:.1f} cm"
    else:
        meets = f"no neighbour within {100 * REACH:.0f} cm"
    return [
        f"pen. {float(rows['no motion']['penetration_ratio'][k]):.2f} %; pushed object {meets}",
        _note(rows["w/o repulsion"], k),
        _note(rows["with repulsion"], k),
        f"MuJoCo; largest move {100 * float(moved.max()):.1f} cm",
    ]


#: The errors compared with "no motion" in the printed table (not the penetration ratio: the
#: scenes before the push do not penetrate, so "no motion" has none).
COMPARED = (("position_error", "position"), ("orientation_error", "orientation"))
#: What :func:`mark_worse_than_no_motion` appends to a row.
WORSE = "← worse than no motion in"


def mark_worse_than_no_motion(markdown: str, tables: Sequence[MetricTable], methods: int) -> str:
    """The printed table (``to_markdown`` of ``tables``, "no motion" first) with a note after each
    prediction row whose position or orientation error, as printed, is above the "no motion"
    row's (every object left in place) of the same object count, and a line saying so under the
    table."""
    lines = markdown.rstrip("\n").split("\n")
    marked = 0
    for i, baseline in enumerate(tables[0].rows):
        for m in range(1, methods):
            row = tables[m].rows[i]
            worse = [  # as printed, 3 decimals; False when either is NaN
                name
                for key, name in COMPARED
                if round(row.values[key], 3) > round(baseline.values[key], 3)
            ]
            if worse:
                lines[2 + i * methods + m] += f" {WORSE} {', '.join(worse)}"
                marked += 1
    if marked:
        lines.append(f"{WORSE} X: the prediction's X error is above that of leaving every "
                     "object in place")  # fmt: skip
    return "\n".join(lines) + "\n"


def _versions(responses: Sequence[PredictResponse]) -> str:
    return ", ".join(f"{name} {version}" for name, version in sorted(responses[0].models.items()))


def repulsion_balance(client: ServiceClient) -> str:
    """The service's repulsion balance β as text (``GET /v1/models``); empty when the client
    cannot ask (a Zenoh client has no HTTP URL)."""
    try:
        infos = client.models().models
    except SqpdError:
        return ""
    for info in infos:
        if info.name == "repulsion" and "balance" in info.metrics:
            return f", beta {info.metrics['balance']:.3g}"
    return ""


def run_gt_demo(options: DemoOptions) -> int:
    """Simulate, predict through the service, print the table, write the PNGs (and JSON, rrd).

    Returns:
        0 (errors raise: ValueError/FileNotFoundError for options, ``SqpdError`` for refused
        requests, ``MissingExtraError`` without rerun-sdk, ``ServiceStartError``).
    """
    options.check()
    if options.rerun_path is not None:
        from sqpd.service.demo.rerun import require_rerun

        require_rerun()
    print(
        f"simulating {options.scenes} pushes in MuJoCo (seed {options.seed}), each chosen among "
        f"up to {CANDIDATES} candidates for the pushed object to meet a neighbour ...",
        flush=True,
    )
    start = time.perf_counter()
    scenes = simulate_scenes(options.scenes, options.seed)
    simulated = time.perf_counter() - start
    meeting = sum(meets_neighbour(s) for s in scenes)
    print(
        f"{meeting} of {len(scenes)} pushes make the pushed object meet a neighbour within "
        f"{100 * REACH:.0f} cm",
        flush=True,
    )
    with open_service(options) as (client, where):
        print(f"predicting them through the {where} ...", flush=True)
        start = time.perf_counter()
        responses = predict_scenes(client, scenes, options.concurrency)
        predicted_in = time.perf_counter() - start
        balance = repulsion_balance(client)
    scenes = [s.with_prediction(r) for s, r in zip(scenes, responses, strict=True)]
    truth = scene_batch(scenes, "truth")
    rows = {label: per_scene_metrics(scene_batch(scenes, stage), truth) for label, stage in ROWS}
    counts = truth.mask.sum(-1)
    tables = [aggregate_by_object_count(v, counts) for v in rows.values()]
    print(mark_worse_than_no_motion(to_markdown(tables, list(rows)), tables, len(ROWS)))
    compute = float(np.median([r.timing_ms.compute for r in responses]))
    per_scene_ms = 1e3 * predicted_in / len(scenes)
    print(f"service: {where}; models: {_versions(responses)}{balance}")
    print(
        f"timing: simulation {simulated:.1f} s; predict + repulsion {per_scene_ms:.0f} ms/scene "
        f"wall ({len(scenes)} requests, up to {options.concurrency} at once; median model call "
        f"{compute:.0f} ms); penetration ratio on {1e3 * MEASUREMENT.voxel_size:.0f} mm voxels"
    )
    start = time.perf_counter()
    written = write_figures(scenes, rows, options.out_dir)
    print(
        f"wrote {len(written)} PNGs ({written[0].name} ...) to {options.out_dir.resolve()} "
        f"in {time.perf_counter() - start:.1f} s"
    )
    if options.json_path is not None:
        options.json_path.write_text(to_json(tables, list(rows)))
        print(f"wrote {options.json_path}")
    if options.rerun_path is not None:
        from sqpd.service.demo.rerun import write_recording

        write_recording(options.rerun_path, scenes)
        print(f"wrote {options.rerun_path} (open it with: rerun {options.rerun_path})")
    return 0


def figure_path(out_dir: Path, index: int) -> Path:
    """The PNG of scene ``index``: ``OUT_DIR/sqpd_demo_scene_<index:03d>.png``."""
    return out_dir / f"sqpd_demo_scene_{index:03d}.png"


def write_figures(
    scenes: Sequence[DemoScene], rows: dict[str, dict[str, Tensor]], out_dir: Path
) -> list[Path]:
    """One four-panel PNG per predicted scene in ``out_dir``; the paths, in scene order."""
    from sqpd.service.demo.figures import render_scene

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for k, scene in enumerate(scenes):
        path = figure_path(out_dir, scene.index)
        render_scene(scene, path, _figure_notes(rows, k, scene))
        paths.append(path)
    return paths
