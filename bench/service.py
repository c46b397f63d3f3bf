"""Benchmark of the prediction service end to end: latency and throughput per transport.

Run: ``python bench/service.py [--quick]`` (``--replicas 1,2``: R-path throughput with 1 and 2
replicas behind a Zenoh router instead, :mod:`bench.replicas`). Starts the service
(``tests.service.helpers``: uvicorn + Zenoh in a spawned process, peer mode on loopback, 1 torch
thread) twice, batching off (``max_delay_ms=0``) and on (``max_delay_ms=2``), and drives it from
this process with 1, 8 and 64 concurrent client threads over HTTP-JSON, HTTP-msgpack and Zenoh
(msgpack query/reply):

- ``/v1/repulse``: 4-object penetrating scenes (``tests.service.helpers.scene_objects``);
- ``/v1/predict`` GT path (objects + push, repulsion on, as the API defaults): with the bundled
  dynamics model when ``models/weights/dynamics.json`` exists, else with the test double
  ``tests.service.helpers:fake_dynamics_core`` (labelled as such: network time excluded);
- ``/v1/predict`` R path (point cloud + push, repulsion on), with the bundled segmentation and
  recognition networks (``models/weights/segmentation.json``, ``recognition.json``): 2048-point
  clouds of 4 objects, the camera clouds ``cloud_before`` of the first clean 4-object records of
  the ``data/push`` test split (read only; ``--data``) with their pushes, else synthetic clouds
  on the visible surfaces (top and sides) of 4 boxes; once per segmentation value
  (``euclidean``, the service default, ``learned``, ``refined``), in the batching-on service
  only (``max_delay_ms=2``; the service's default 0 also batches the requests already waiting,
  and 2 ms is under 1 % of an R-path call) and at 1 and 8 concurrent clients. Its cells last
  longer (``--r-seconds``: 3 s with ``--quick``, 10 s otherwise) and warm up with 1 request per
  thread, as one R-path call takes hundreds of milliseconds on these cores.

Prints Markdown tables (p50/p99 latency in ms, answers/s, mean batch size from the answers,
errors, other load) and the targets with measured / target. Latency is client-side wall time
per request; throughput is answers / wall time of the cell. The client threads share the
2 cores with the service, so at concurrency 64 the client's own CPU use is part of the result.
'other load' is the CPU (in cores) used by processes other than this benchmark and its
services while a cell ran (/proc/stat): above about 0.3 the cell was disturbed.

``--cpu-latency-hold`` holds the CPUs' wake-up latency at 0 µs while it runs
(:mod:`bench.cpu_latency`, root only): a deployment choice whose effect this measures.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import statistics
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``bench`` and ``tests`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx
import numpy as np
import torch
from numpy.typing import NDArray

from bench import cpu_latency
from sqpd.client import codec
from sqpd.client.sim.dataset_format import MANIFEST, TABLE_Z
from sqpd.models.data import load_split_arrays
from sqpd.models.repulsion import repulse
from sqpd.models.threads import set_torch_threads
from sqpd.service.loading import BUNDLED
from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port, scene_objects, zenoh_session

TRANSPORTS = ("http-json", "http-msgpack", "zenoh")
CONCURRENCY = (1, 8, 64)
DELAYS_MS = (0.0, 2.0)
TARGET_HTTP_P50_MS = 5.0
TARGET_ZENOH_P50_MS = 3.0
TARGET_GT_THROUGHPUT = 500.0
TARGET_R_P50_MS = 150.0
SCENES = 16  # distinct request bodies per operation, cycled
PUSH = {"start": [-0.25, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}
#: R path: segmentation values in order (the first is the service default), client counts,
#: the batcher delay of the pass that runs it (batching on), points and objects per cloud.
R_SEGMENTATIONS = ("contact", "euclidean", "learned", "refined")
R_CONCURRENCY = (1, 8)
R_DELAY_MS = 2.0
R_POINTS = 2048
R_OBJECTS = 4
DATA = Path(__file__).resolve().parent.parent / "data" / "push"
#: The in-process breakdown's idle row: about the gap a service's model worker waits between
#: requests at concurrency 1 (the answer's way back, the client, the next request's way in).
IDLE_S = 0.002


# ------------------------------------------------------------------------------ CPU load


def _cpu_jiffies() -> tuple[int, int]:
    """(busy, total) jiffies of the whole machine."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:]]
    idle = fields[3] + fields[4]
    return sum(fields) - idle, sum(fields)


def _process_jiffies(pids: list[int]) -> int:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += int(parts[11]) + int(parts[12])  # utime, stime
        except (FileNotFoundError, IndexError, ValueError):
            pass
    return total


class LoadMeter:
    """CPU used by other processes (in cores) between start() and stop()."""

    def __init__(self, pids: list[int]) -> None:
        self.pids = pids
        self.hz = os.sysconf("SC_CLK_TCK")
        self._start = (0, 0, 0, 0.0)

    def start(self) -> None:
        busy, total = _cpu_jiffies()
        self._start = (busy, total, _process_jiffies(self.pids), time.monotonic())

    def stop(self) -> float:
        busy, _total = _cpu_jiffies()
        ours = _process_jiffies(self.pids)
        busy0, _t0, ours0, t0 = self._start
        seconds = max(time.monotonic() - t0, 1e-6)
        return max(0.0, ((busy - busy0) - (ours - ours0)) / self.hz / seconds)


# ------------------------------------------------------------------------------ requests


@dataclass
class Cell:
    operation: str
    label: str
    transport: str
    concurrency: int
    delay_ms: float
    latencies_ms: list[float]
    batch_sizes: list[int]
    errors: Counter[str]  # kind of error -> requests
    seconds: float
    other_load: float
    segmentation: str | None = None  # R path only
    objects: list[int] = field(default_factory=list)  # objects per answer
    #: per answer: (client-side ms, the answer's timing_ms queue, compute), see :data:`Timings`
    timings: list[tuple[float, float, float]] = field(default_factory=list)

    @property
    def p50(self) -> float:
        return statistics.median(self.latencies_ms) if self.latencies_ms else float("nan")

    @property
    def p99(self) -> float:
        if not self.latencies_ms:
            return float("nan")
        ordered = sorted(self.latencies_ms)
        return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]

    @property
    def throughput(self) -> float:
        return len(self.latencies_ms) / self.seconds if self.seconds > 0 else 0.0


def bodies(operation: str) -> list[dict[str, Any]]:
    if operation == "repulse":
        return [{"objects": scene_objects(4, seed=100 + i)} for i in range(SCENES)]
    return [
        {"objects": scene_objects(4, seed=200 + i, penetrating=False), "push": PUSH}
        for i in range(SCENES)
    ]


def box_surface_cloud(rng: np.random.Generator, points: int, boxes: int) -> NDArray[np.float32]:
    """(points, 3) float32: points uniform on the top and the four sides of ``boxes`` upright
    boxes (half-lengths 2–4.5 cm, heights 4–12 cm, random yaw) standing apart on a 2 × 2 grid
    (15 cm spacing, jittered ±1 cm: at least 2 mm apart) on the table at ``TABLE_Z``; metres,
    shuffled."""
    share = [len(range(i, points, boxes)) for i in range(boxes)]
    parts = []
    for i in range(boxes):
        a = rng.uniform((0.02, 0.02, 0.02), (0.045, 0.045, 0.06))
        local = rng.uniform(-1.0, 1.0, size=(share[i], 3)) * a
        # faces: +z (top), ±x, ±y, chosen in proportion to their areas
        areas = np.array([a[0] * a[1], a[1] * a[2], a[1] * a[2], a[0] * a[2], a[0] * a[2]])
        face = rng.choice(5, size=share[i], p=areas / areas.sum())
        local[face == 0, 2] = a[2]
        local[face == 1, 0] = a[0]
        local[face == 2, 0] = -a[0]
        local[face == 3, 1] = a[1]
        local[face == 4, 1] = -a[1]
        yaw = rng.uniform(0.0, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rotated = local @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        centre = np.array([0.40 + 0.15 * (i % 2), -0.075 + 0.15 * (i // 2 % 2), 0.0])
        centre[:2] += rng.uniform(-0.01, 0.01, size=2)
        centre[2] = TABLE_Z + a[2]
        parts.append(rotated + centre)
    cloud = np.concatenate(parts)[rng.permutation(points)]
    return cloud.astype(np.float32)


def r_scenes(data: Path, count: int) -> tuple[list[dict[str, Any]], str]:
    """``count`` R-path scenes (``point_cloud``, ``table_z``, ``push``) and where they come
    from: the first clean test records of ``data`` with :data:`R_OBJECTS` objects (camera clouds
    of :data:`R_POINTS` points), else synthetic box clouds (:func:`box_surface_cloud`)."""
    if (data / MANIFEST).exists() and (data / "test").is_dir():
        fields = ("cloud_before", "push_start", "push_direction")
        arrays = load_split_arrays(data, "test", fields)
        rows = torch.nonzero(arrays["n_objects"] == R_OBJECTS).flatten()[:count]
        if len(rows) > 0 and arrays["cloud_before"].shape[1] == R_POINTS:
            scenes = [
                {
                    "point_cloud": {"points": arrays["cloud_before"][r].float().numpy()},
                    "table_z": TABLE_Z,
                    "push": {
                        "start": arrays["push_start"][r].tolist(),
                        "direction": arrays["push_direction"][r].tolist(),
                    },
                }
                for r in rows.tolist()
            ]
            return scenes, (
                f"{data} test split (read only): camera clouds `cloud_before` of the first "
                f"{len(scenes)} clean records with {R_OBJECTS} objects, their pushes"
            )
    rng = np.random.default_rng(4000)
    scenes = []
    for _ in range(count):
        cloud = box_surface_cloud(rng, R_POINTS, R_OBJECTS)
        start = [float(cloud[:, 0].mean()) - 0.15, float(cloud[:, 1].mean()), TABLE_Z + 0.02]
        scenes.append(
            {
                "point_cloud": {"points": cloud},
                "table_z": TABLE_Z,
                "push": {"start": start, "direction": [1.0, 0.0, 0.0]},
            }
        )
    return scenes, (
        f"synthetic (no dataset at {data}): {count} clouds on the tops and sides of "
        f"{R_OBJECTS} boxes (seed 4000), pushes +x from 15 cm before the cloud's centre"
    )


#: A request: (None, batch size, objects) when answered, else (the error's kind, 0, 0).
Call = Callable[[int], tuple[str | None, int, int]]
#: Where the callers put each answer's (client-side ms from sending to the decoded answer, the
#: service's ``timing_ms.queue``, ``timing_ms.compute``); None: not recorded.
Timings = list[tuple[float, float, float]] | None


def _timed(timings: Timings, begin: float, answer: dict[str, Any]) -> None:
    if timings is not None:
        spent = answer.get("timing_ms") or {}
        ms = 1e3 * (time.perf_counter() - begin)
        timings.append((ms, float(spent.get("queue", 0.0)), float(spent.get("compute", 0.0))))


def error_code(body: bytes, media: str | None) -> str:
    """The ``code`` of an error answer's body (JSON or msgpack), else ``?``."""
    decoded: Any = None
    for kind in (media,) if media else (codec.MSGPACK, codec.JSON):
        try:
            decoded = codec.decode(body, kind)
            break
        except codec.CodecError:
            continue
    error = decoded.get("error", decoded) if isinstance(decoded, dict) else {}
    return str(error.get("code", "?")) if isinstance(error, dict) else "?"


def http_caller(
    url: str, payloads: list[bytes], media: str, timings: Timings = None
) -> Callable[[], Call]:
    """A factory of per-thread callers (one httpx.Client per thread)."""
    local = threading.local()

    def make() -> Call:
        def call(i: int) -> tuple[str | None, int, int]:
            client = getattr(local, "client", None)
            if client is None:
                client = httpx.Client(timeout=60.0)
                local.client = client
            begin = time.perf_counter()
            r = client.post(
                url,
                content=payloads[i % len(payloads)],
                headers={"content-type": media, "accept": media},
            )
            if r.status_code != 200:
                return f"HTTP {r.status_code} {error_code(r.content, media)}", 0, 0
            answer = codec.decode(r.content, r.headers.get("content-type", media))
            _timed(timings, begin, answer)
            return None, int(answer.get("batch_size") or 1), len(answer.get("objects") or [])

        return call

    return make


def zenoh_caller(
    session: Any, key: str, payloads: list[bytes], timings: Timings = None
) -> Callable[[], Call]:
    def make() -> Call:
        def call(i: int) -> tuple[str | None, int, int]:
            begin = time.perf_counter()
            replies = list(session.get(key, payload=payloads[i % len(payloads)], timeout=60.0))
            if len(replies) != 1:
                return f"{len(replies)} replies", 0, 0
            if replies[0].ok is None:
                return f"Zenoh {error_code(replies[0].err.payload.to_bytes(), None)}", 0, 0
            answer = codec.decode(replies[0].ok.payload.to_bytes())
            _timed(timings, begin, answer)
            return None, int(answer.get("batch_size") or 1), len(answer.get("objects") or [])

        return call

    return make


def run_cell(
    make: Callable[[], Call], concurrency: int, seconds: float, warm: int = 2
) -> tuple[list[float], list[int], list[int], Counter[str], float]:
    """Closed loop: ``concurrency`` threads send back-to-back for ``seconds`` (after a warm-up of
    ``warm`` requests per thread). Returns latencies (ms), batch sizes, objects per answer,
    errors by kind, wall seconds."""
    latencies: list[float] = []
    batches: list[int] = []
    objects: list[int] = []
    errors: Counter[str] = Counter()
    lock = threading.Lock()
    stop_at = 0.0
    counter = iter(range(10**9))

    def worker(warm: int) -> None:
        call = make()
        for _ in range(warm):
            call(next(counter))
        while time.perf_counter() < stop_at:
            i = next(counter)
            t = time.perf_counter()
            error, batch, found = call(i)
            ms = 1e3 * (time.perf_counter() - t)
            with lock:
                if error is None:
                    latencies.append(ms)
                    batches.append(batch)
                    objects.append(found)
                else:
                    errors[error] += 1

    with ThreadPoolExecutor(concurrency) as pool:
        # Warm-up: every thread makes its client and sends ``warm`` requests, not timed.
        stop_at = 0.0
        list(pool.map(worker, [warm] * concurrency))
        start = time.perf_counter()
        stop_at = start + seconds
        list(pool.map(worker, [0] * concurrency))
        wall = time.perf_counter() - start
    return latencies, batches, objects, errors, wall


@dataclass
class Plan:
    """The cells of one operation: request bodies, passes (max_delay_ms), client counts."""

    operation: str  # the Cell's operation: "repulse", "predict" (GT), "predict-r"
    endpoint: str  # /v1/<endpoint>, sqpd/v1/<endpoint>
    label: str
    segmentation: str | None
    bodies: list[dict[str, Any]]
    delays_ms: tuple[float, ...]
    concurrency: tuple[int, ...]
    seconds: float
    warm: int


# ------------------------------------------------------------------------------ printing


def r_objects(cells: list[Cell]) -> str:
    """'euclidean 3.6, learned 3.1, …': mean objects per R-path answer, per segmentation."""
    parts = []
    for name in R_SEGMENTATIONS:
        found = [n for c in cells if c.segmentation == name for n in c.objects]
        if found:
            parts.append(f"{name} {statistics.fmean(found):.2f}")
    return ", ".join(parts)


def fmt(x: float, digits: int = 2) -> str:
    if x != x:  # NaN
        return "-"
    return f"{x:.{digits}f}" if abs(x) < 100 else f"{x:.0f}"


def table(cells: list[Cell]) -> str:
    lines = [
        "| operation | transport | concurrency | max_delay_ms | p50 ms | p99 ms | answers/s "
        "| mean batch | answers | errors | other load (cores) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        mean_batch = statistics.fmean(c.batch_sizes) if c.batch_sizes else float("nan")
        lines.append(
            f"| {c.label} | {c.transport} | {c.concurrency} | {c.delay_ms:g} | {fmt(c.p50)} "
            f"| {fmt(c.p99)} | {fmt(c.throughput, 0)} | {fmt(mean_batch, 1)} "
            f"| {len(c.latencies_ms)} | {c.errors.total()} | {fmt(c.other_load)} |"
        )
    failed = [c for c in cells if c.errors]
    if failed:
        lines.append("")
        lines.append("Errors by kind: " + "; ".join(
            f"{c.label} {c.transport} c={c.concurrency} delay {c.delay_ms:g}: "
            + ", ".join(f"{n}× {kind}" for kind, n in c.errors.most_common())
            for c in failed
        ) + ".")  # fmt: skip
    return "\n".join(lines)


def floors(url: str, session: Any, repeats: int = 200) -> dict[str, float]:
    """p50 ms of a request that does no work, over the stacks the benchmark drives: HTTP
    ``GET /livez`` (httpx, uvicorn, FastAPI; no body, no batcher) and the Zenoh ``models``
    query (session, intake worker, reply; no batcher)."""
    out = {}
    with httpx.Client(timeout=60.0) as client:
        calls: dict[str, Callable[[], object]] = {
            "http": lambda: client.get(f"{url}/livez"),
            "zenoh": lambda: list(session.get("sqpd/v1/models", timeout=60.0)),
        }
        for name, call in calls.items():
            for _ in range(20):
                call()
            times = []
            for _ in range(repeats):
                begin = time.perf_counter()
                call()
                times.append(1e3 * (time.perf_counter() - begin))
            out[name] = statistics.median(times)
    return out


def transport_table(cells: list[Cell], floor_ms: dict[str, float]) -> str:
    """Where the end-to-end time of a GT predict goes at concurrency 1 (batching off): the
    service's own account of each answer (``timing_ms``: the model call, the batcher queue)
    and the rest, per request, against the p50 of a request that does no work."""
    rows = [
        "| transport | end to end p50 ms | model call (`timing_ms.compute`) | batcher queue "
        "(`timing_ms.queue`) | the rest | a request doing no work (same stack) |",
        "|---|---|---|---|---|---|",
    ]
    for c in cells:
        if not (c.operation == "predict" and c.concurrency == 1 and c.delay_ms == 0.0):
            continue
        if not c.timings:
            continue
        total, queue, compute = (statistics.median(t[k] for t in c.timings) for k in range(3))
        rest = statistics.median(t[0] - t[1] - t[2] for t in c.timings)
        floor = floor_ms.get("zenoh" if c.transport == "zenoh" else "http", float("nan"))
        rows.append(
            f"| {c.transport} | {fmt(total, 3)} | {fmt(compute, 3)} | {fmt(queue, 3)} "
            f"| {fmt(rest, 3)} | {fmt(floor, 3)} |"
        )
    return "\n".join(rows)


def targets(cells: list[Cell], gt_label: str, r_missing: str | None = None) -> str:
    def pick(transport: str | None, concurrency: int) -> list[Cell]:
        return [
            c
            for c in cells
            if c.operation == "predict"
            and c.concurrency == concurrency
            and (transport is None or c.transport == transport)
            and c.latencies_ms
        ]

    rows = [
        "| target | measured (best cell) | target value | measured / target | met |",
        "|---|---|---|---|---|",
    ]
    for transport, limit in (
        ("http-json", TARGET_HTTP_P50_MS),
        ("http-msgpack", TARGET_HTTP_P50_MS),
        ("zenoh", TARGET_ZENOH_P50_MS),
    ):
        found = pick(transport, 1)
        if not found:
            continue
        best = min(found, key=lambda c: c.p50)
        rows.append(
            f"| {gt_label} p50, {transport}, concurrency 1 | {fmt(best.p50)} ms "
            f"(max_delay_ms {best.delay_ms:g}) | ≤ {limit:g} ms | {best.p50 / limit:.2f}× "
            f"| {'yes' if best.p50 <= limit else 'no'} |"
        )
    found = pick(None, 64)
    if found:
        best = max(found, key=lambda c: c.throughput)
        rows.append(
            f"| {gt_label} throughput, concurrency 64 | {best.throughput:.0f} scenes/s "
            f"({best.transport}, max_delay_ms {best.delay_ms:g}) | ≥ {TARGET_GT_THROUGHPUT:g} "
            f"scenes/s | {best.throughput / TARGET_GT_THROUGHPUT:.2f}× "
            f"| {'yes' if best.throughput >= TARGET_GT_THROUGHPUT else 'no'} |"
        )
    r_target = f"R path ({R_POINTS} points, {R_OBJECTS} objects) p50"
    r_cells = [c for c in cells if c.operation == "predict-r" and c.concurrency == 1]
    if not r_cells:
        rows.append(
            f"| {r_target} | not measured: {r_missing or 'no R-path cells'} "
            f"| ≤ {TARGET_R_P50_MS:g} ms | - | no |"
        )
    for segmentation in R_SEGMENTATIONS:
        found = [c for c in r_cells if c.segmentation == segmentation and c.latencies_ms]
        if not found:
            continue
        best = min(found, key=lambda c: c.p50)
        met = "yes" if best.p50 <= TARGET_R_P50_MS else "no"
        rows.append(
            f"| {r_target}, segmentation {segmentation}, concurrency 1 | {fmt(best.p50)} ms "
            f"({best.transport}, max_delay_ms {best.delay_ms:g}) | ≤ {TARGET_R_P50_MS:g} ms "
            f"| {best.p50 / TARGET_R_P50_MS:.2f}× | {met} |"
        )
    return "\n".join(rows)


# ------------------------------------------------------------------------------ main


def breakdown(repeats: int = 200) -> str:
    """Where one GT predict request's time goes inside the service, in-process on the bundled
    models (p50 over ``repeats`` runs of each stage, one torch thread): the stages the model
    core runs in order, and their sum; wall-clock and this thread's CPU time
    (``time.thread_time``), which other processes on the cores do not inflate."""
    from sqpd.client.schema import PredictRequest
    from sqpd.models.measurement import PenetrationMeasure
    from sqpd.models.nets.contact_kernel import compiled_contact_features
    from sqpd.models.nets.dynamics_contact import contact_features
    from sqpd.models.nets.dynamics_encoding import encode_push
    from sqpd.models.scene_builder import tilted_scenes
    from sqpd.service.core import ModelCore, _predicted_objects, wire_scene

    core = ModelCore.load(None)
    core.warm_up()
    request = PredictRequest.model_validate(bodies("predict")[0])
    data = codec.encode(bodies("predict")[0], codec.MSGPACK)
    objects = request.objects
    assert objects is not None
    scene = wire_scene([objects])
    start = torch.tensor([request.push.start])
    direction = torch.tensor([request.push.direction])
    table0 = torch.zeros(1)
    dynamics = core.gt.dynamics
    assert dynamics is not None
    step = core.gt.predict(scene, start, direction, table0, check_overlap=True)
    predicted = step.predicted
    repulsed = step.final
    inputs = encode_push(scene, start, direction, table0)  # the network's inputs, float32
    # MuJoCo's settled poses are tilted by ~0.02 mrad: compiled (snapped upright) or torch.
    settled = tilted_scenes(scene, 2e-5, seed=0)
    exact = PenetrationMeasure(core.gt.measurement.voxel_size, upright_snap=0.0)
    answer = core.predict([request])[0]
    encoded = codec.encode(answer, codec.MSGPACK)
    stages: list[tuple[str, Callable[[], object]]] = [
        ("decode + validate (msgpack → PredictRequest)",
         lambda: PredictRequest.model_validate(codec.decode(data, codec.MSGPACK))),
        ("wire → SceneBatch", lambda: wire_scene([objects])),
        ("dynamics network", lambda: dynamics.predict(scene, start, direction, table0)),
        ("· its contact features, compiled (inference)",
         lambda: compiled_contact_features(inputs.x, inputs.a)),
        ("· the same, torch (reference; training)", lambda: contact_features(inputs.x, inputs.a)),
        ("repulsion", lambda: repulse(predicted, core.repulsion_config)),
        ("measurement (input, predicted, repulsed: one call)",
         lambda: core.gt.measure_before_after(predicted, repulsed, scene)),
        ("· measurement of the input tilted 0.02 mrad (compiled, snapped upright)",
         lambda: core.gt.measurement(settled)),
        ("· the same, torch (upright_snap 0)", lambda: exact(settled)),
        ("SceneBatch → wire objects",
         lambda: _predicted_objects(step, [objects], [list(range(len(objects)))])),
        ("encode the answer (PredictResponse → msgpack)",
         lambda: codec.encode(answer, codec.MSGPACK)),
        ("the client's decode (msgpack → dict)", lambda: codec.decode(encoded, codec.MSGPACK)),
        ("core.predict (wire → SceneBatch to SceneBatch → wire)",
         lambda: core.predict([request])),
        (f"· the same, {1e3 * IDLE_S:g} ms idle (sleep) before each call",
         lambda: core.predict([request])),
    ]  # fmt: skip
    rows = []
    total, total_cpu = 0.0, 0.0
    for name, run in stages:
        run()
        times, cpu = [], []
        idle = "idle (sleep)" in name
        for _ in range(repeats):
            if idle:
                time.sleep(IDLE_S)
            begin, begin_cpu = time.perf_counter(), time.thread_time()
            run()
            cpu.append(time.thread_time() - begin_cpu)
            times.append(time.perf_counter() - begin)
        p50, p50_cpu = 1e3 * statistics.median(times), 1e3 * statistics.median(cpu)
        if not name.startswith(("core.predict", "·")):  # '·': a detail, not a stage
            total, total_cpu = total + p50, total_cpu + p50_cpu
        rows.append(f"| {name} | {fmt(p50, 3)} | {fmt(p50_cpu, 3)} |")
    rows.insert(-2, f"| sum of the stages | {fmt(total, 3)} | {fmt(total_cpu, 3)} |")
    return "\n".join(["| stage | p50 ms | p50 CPU ms |", "|---|---|---|", *rows])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short cells (under a minute)")
    parser.add_argument("--seconds", type=float, default=None, help="seconds per cell")
    parser.add_argument(
        "--r-seconds", type=float, default=None, help="seconds per R-path cell (10; --quick: 3)"
    )
    parser.add_argument(
        "--data", type=Path, default=DATA, help="dataset for the R-path clouds (read only)"
    )
    parser.add_argument(
        "--replicas", default=None, metavar="N,M",
        help="instead: R-path throughput with N, M replicas behind a router (bench/replicas.py)",
    )  # fmt: skip
    parser.add_argument(
        "--cpu-latency-hold", action="store_true",
        help="hold /dev/cpu_dma_latency at 0 us while it runs (idle CPUs poll instead of "
        "halting; needs root; bench/cpu_latency.py); default off",
    )  # fmt: skip
    args = parser.parse_args(argv)
    with contextlib.ExitStack() as stack:
        if args.cpu_latency_hold:
            try:
                stack.enter_context(cpu_latency.held(0))
            except OSError as exc:
                parser.error(f"--cpu-latency-hold needs {cpu_latency.DEVICE} (Linux, root): {exc}")
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    if args.replicas is not None:
        from bench.replicas import run

        per_row = args.r_seconds if args.r_seconds is not None else (5.0 if args.quick else 20.0)
        return run([int(n) for n in args.replicas.split(",")], per_row, args.data)
    seconds = args.seconds if args.seconds is not None else (0.3 if args.quick else 2.0)
    r_seconds = args.r_seconds if args.r_seconds is not None else (3.0 if args.quick else 10.0)
    set_torch_threads(1)

    has_model = (BUNDLED / "dynamics.json").exists()
    has_recognition = all((BUNDLED / f"{n}.json").exists() for n in ("segmentation", "recognition"))
    r_missing = None
    if not has_model:
        r_missing = f"no bundled dynamics model ({BUNDLED / 'dynamics.json'})"
    elif not has_recognition:
        r_missing = f"no segmentation.json and recognition.json in {BUNDLED}"
    factory = None if has_model else "tests.service.helpers:fake_dynamics_core"
    gt_label = "predict (GT)" if has_model else "predict (GT, test double)"
    began = time.perf_counter()
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    print("# Service benchmark\n")
    print(f"- date: {started}")
    print(
        f"- machine: {platform.platform()}; {os.cpu_count()} CPU cores; Python "
        f"{platform.python_version()}; torch {torch.__version__}"
    )
    print(
        f"- command: `python bench/service.py{' --quick' if args.quick else ''}"
        f"{' --cpu-latency-hold' if args.cpu_latency_hold else ''}` "
        f"({seconds:g} s per cell, R path {r_seconds:g} s per cell; closed loop, after a "
        "warm-up of 2 requests per thread, R path 1)"
    )
    print(
        "- service: uvicorn + Zenoh (peer, loopback) in a spawned process, torch_threads 1, "
        "max_batch_size 32; client threads in this process on the same 2 cores"
    )
    print(
        "- CPU wake-up latency: "
        + ("held at 0 µs (`--cpu-latency-hold`: idle CPUs poll, they do not halt)"
           if args.cpu_latency_hold else "the system's (idle CPUs may halt)")
    )  # fmt: skip
    if has_model:
        print(f"- predict: the bundled dynamics model ({BUNDLED / 'dynamics.json'})")
    else:
        print(
            "- predict: **test double** `tests.service.helpers:fake_dynamics_core` (no "
            f"{BUNDLED / 'dynamics.json'} yet): the network's time is not included"
        )
    plans = [
        Plan("repulse", "repulse", "repulse", None, bodies("repulse"), DELAYS_MS, CONCURRENCY,
             seconds, 2),
        Plan("predict", "predict", gt_label, None, bodies("predict"), DELAYS_MS, CONCURRENCY,
             seconds, 2),
    ]  # fmt: skip
    if r_missing is None:
        scenes, source = r_scenes(args.data, SCENES)
        print(
            f"- R path: `/v1/predict` with `point_cloud` ({R_POINTS} points, {R_OBJECTS} "
            f"objects) and repulsion, bundled segmentation + recognition networks, "
            f"`segmentation` {', '.join(R_SEGMENTATIONS)} (default {R_SEGMENTATIONS[0]}); "
            f"{R_SEGMENTATIONS[0]}: max_delay_ms {', '.join(f'{d:g}' for d in DELAYS_MS)} at "
            f"{', '.join(map(str, CONCURRENCY))} clients, the others max_delay_ms "
            f"{R_DELAY_MS:g} at {', '.join(map(str, R_CONCURRENCY))}; clouds: {source}\n"
        )
        for name in R_SEGMENTATIONS:
            # The default segmenter gets the GT path's full grid; the others a shorter one.
            default = name == R_SEGMENTATIONS[0]
            plans.append(
                Plan("predict-r", "predict", f"predict (R, {name})", name,
                     [{**scene, "segmentation": name} for scene in scenes],
                     DELAYS_MS if default else (R_DELAY_MS,),
                     CONCURRENCY if default else R_CONCURRENCY, r_seconds, 1)
            )  # fmt: skip
    else:
        print(f"- R path: not measured, {r_missing}\n")

    encoded = [
        {
            media: [codec.encode(b, media) for b in plan.bodies]
            for media in (codec.JSON, codec.MSGPACK)
        }
        for plan in plans
    ]
    cells: list[Cell] = []
    floor_ms: dict[str, float] = {}
    for delay in DELAYS_MS:
        zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        settings = Settings(
            port=free_port(),
            zenoh_listen=[zenoh_endpoint],
            max_delay_ms=delay,
            max_batch_size=32,
            torch_threads=1,
        )
        service = ServiceProcess(settings, factory=factory).start().wait()
        session = zenoh_session("peer", [zenoh_endpoint])
        try:
            time.sleep(0.5)  # let the Zenoh peers finish declaring
            if delay == 0.0:
                floor_ms = floors(service.url, session)
            pid = service.process.pid
            meter = LoadMeter([os.getpid(), *([pid] if pid is not None else [])])
            for plan, payloads in zip(plans, encoded, strict=True):
                if delay not in plan.delays_ms:
                    continue
                for transport in TRANSPORTS:
                    path = plan.endpoint
                    for concurrency in plan.concurrency:
                        timings: list[tuple[float, float, float]] = []
                        if transport == "zenoh":
                            make = zenoh_caller(session, f"sqpd/v1/{path}",
                                                payloads[codec.MSGPACK], timings)  # fmt: skip
                        else:
                            media = codec.JSON if transport == "http-json" else codec.MSGPACK
                            make = http_caller(f"{service.url}/v1/{path}", payloads[media], media,
                                               timings)  # fmt: skip
                        meter.start()
                        lat, batches, found, errors, wall = run_cell(
                            make, concurrency, plan.seconds, plan.warm
                        )
                        load = meter.stop()
                        cell = Cell(plan.operation, plan.label, transport, concurrency, delay,
                                    lat, batches, errors, wall, load, plan.segmentation,
                                    found, timings[len(timings) - len(lat) :])  # fmt: skip
                        cells.append(cell)
                        print(
                            f"<!-- {plan.label} {transport} c={concurrency} delay={delay:g}: "
                            f"p50 {fmt(cell.p50)} ms, {cell.throughput:.0f}/s, "
                            f"{errors.total()} errors {dict(errors) or ''} -->",
                            flush=True,
                        )
        finally:
            session.close()
            service.stop()

    print("\n## Latency and throughput\n")
    print(table(cells))
    print(
        "\nLatency: client-side wall time per request (encode, send, queue, compute, decode). "
        "'mean batch': the `batch_size` the answers report (requests per model call). "
        "Throughput at concurrency 64 includes the cost of 64 client threads on the same "
        "2 cores."
    )
    recognised = r_objects(cells)
    if recognised:
        print(
            f"\nR path, objects per answer (mean over the answers of its cells; the clouds hold "
            f"{R_OBJECTS}): {recognised}."
        )
    print("\n## Targets\n")
    print(targets(cells, gt_label, r_missing))
    if has_model:
        print("\n## Where a GT predict request's time goes (in-process, 1 thread)\n")
        print(breakdown(50 if args.quick else 200))
        print(
            "\nThe rest of the end-to-end latency is the transport (below; HTTP: uvicorn, "
            "FastAPI, the body read; Zenoh: the session and its worker hand-offs), the "
            "micro-batcher's queue and the client."
        )
    print("\n## Where the end-to-end time goes (GT predict, concurrency 1, max_delay_ms 0)\n")
    print(transport_table(cells, floor_ms))
    print(
        "\nPer request (p50 of each column; 'the rest' is the p50 of end to end − queue − "
        "model call): the client's wall time from sending the pre-encoded body to the decoded "
        "answer; the model call and the queue are the service's own `timing_ms`. The rest is "
        "the client (httpx / the Zenoh session), the loopback, the server's framework (uvicorn "
        "+ FastAPI / the Zenoh callback and intake workers), decode + validate, the engine's "
        "futures and thread hand-offs, the answer's encoding and the client's decode; the last "
        "column is a request doing no work over the same stack (HTTP `GET /livez`; Zenoh "
        "`sqpd/v1/models`, which goes through the intake but not the batcher). The model call "
        "in the service is longer than in-process `core.predict` above when the service's "
        "other threads (event loop, Zenoh) and the clients share the 2 cores."
    )
    finished = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    print(f"\n(finished {finished}, {time.perf_counter() - began:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
