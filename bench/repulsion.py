"""Benchmark of the repulsion module against two baselines run in the same process.

Run: ``python bench/repulsion.py [--quick]``. Prints Markdown tables:

(a) latency per scene (one scene at a time) for 2, 3, 4, 8 objects, voxel sizes 5 and 10 mm,
    1 and 2 torch threads, beside the Algorithm-1 loop transcription and MuJoCo depenetration
    (``bench/baselines.py``), with ratios baseline time / ours;
(b) throughput (scenes/s) of 4-object scenes in batches of 1, 64 and 1024 at 1 and 2 threads,
    beside the loop baseline's (it handles one scene at a time);
(c) quality: total planar translation per scene of each method against the python-fcl lower
    bounds, fraction separated, and the deepest penetration left between the superquadrics
    (1 mm voxels) and between the true boxes and cylinders (fcl), for ours (default: surface
    stopping at 1 mm), ours with the thesis's voxel rule, the loop and MuJoCo;
(e) tilted objects: the 4-object latency scenes with every object tilted by a settled MuJoCo
    pose's tilt (0.02 mrad), a robot estimate's (0.5 mrad) and beyond the upright snap
    (10 mrad, the torch path), with the path taken, time / upright time and the depth left on
    the real (tilted) shapes;
(d) the targets (p50 ≤ 2 ms for one 4-object scene on one thread; ≥ 2000 scenes/s batched;
    superquadric depth left ≤ 1 mm at p99; Σ motion ≤ 1.3× the fcl matching bound; ≥ 3× faster
    than MuJoCo depenetration), with measured / target.

Scenes come from :func:`sqpd.models.scene_builder.random_scenes` with fixed seeds and exactly n
objects each (penetration 2–20 mm as placed). Ours is :func:`sqpd.models.repulsion.repulse` with
``RepulsionConfig(voxel_size=...)``, the other settings at their defaults (printed in the
header). Times are wall-clock
(``time.perf_counter``), after a warm-up. The full run takes about 2 minutes on 2 cores;
``--quick`` about 40 s (60 s when another process shares the cores).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.baselines import (
    algorithm1_loop,
    fcl_max_penetration,
    matching_separation_bound,
    minimum_separating_translation,
    mujoco_depenetrate,
    planar_translation,
)
from sqpd.models.measurement import PenetrationMeasure
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes, tilted_scenes

OBJECT_COUNTS = (2, 3, 4, 8)
VOXEL_SIZES = (0.005, 0.010)
THREADS = (1, 2)
TARGET_LATENCY_S = 0.002
TARGET_THROUGHPUT = 2000.0
#: The thesis's stopping rule (deepest voxel centre within 5 mm), for the 'thesis rule' rows.
THESIS_RULE = RepulsionConfig(stopping="voxel", tolerance=0.005)
#: Resolution of the check of the superquadrics' remaining overlap, metres (voxel centres of
#: every object inside every other; independent of the surface samples repulsion stops on).
CHECK_VOXEL = 0.001
#: The remaining-depth target, metres (p99 over scenes of 2–8 objects).
TARGET_DEPTH = 0.001
#: The planar-motion target: Σ‖Δxy‖ at most this multiple of the fcl matching bound.
TARGET_MOTION = 1.3
#: Tilts of table (e), radians: a settled MuJoCo pose (data/push: ≤ 2.2e-5), a robot's estimate,
#: and one beyond RepulsionConfig.upright_snap for every object (the torch path).
TILTS = (2e-5, 5e-4, 1e-2)


@dataclass(frozen=True)
class Sizes:
    """How much to run. scenes: scenes per latency cell (ours and MuJoCo); repeats: timed runs
    of ours per scene (the median is kept); loop_scenes: scenes for the loop baseline (the first
    of the same scenes); batches: throughput batch sizes; batch_repeats: timed runs per batch."""

    scenes: int
    repeats: int
    loop_scenes: int
    batches: tuple[int, ...]
    batch_repeats: int


FULL = Sizes(scenes=30, repeats=3, loop_scenes=6, batches=(1, 64, 1024), batch_repeats=2)
QUICK = Sizes(scenes=3, repeats=1, loop_scenes=1, batches=(1, 64, 256), batch_repeats=1)


class OtherLoad:
    """Average CPU use (in cores) of everything except this process since construction.

    From /proc/stat (machine busy time) minus this process's own CPU time (``os.times``). A value
    near 1 means another process kept one of the two cores busy: 2-thread timings are then
    disturbed (an OpenMP thread waits for a descheduled peer), 1-thread ones less so.
    """

    def __init__(self) -> None:
        self.start = self._sample()

    @staticmethod
    def _sample() -> tuple[float, float, float]:
        try:
            fields = [float(v) for v in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
            busy = (sum(fields) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            busy = float("nan")
        own = os.times()
        return time.perf_counter(), busy, own.user + own.system

    def cores(self) -> float:
        """Other processes' average CPU use since construction, cores."""
        wall, busy, own = self._sample()
        elapsed = wall - self.start[0]
        other = (busy - self.start[1]) - (own - self.start[2])
        return max(0.0, other / elapsed) if elapsed > 0 else float("nan")


def seed_for(objects: int) -> int:
    """The fixed scene seed of the n-object latency scenes."""
    return 1000 + objects


def time_repulse(scene: SceneBatch, cfg: RepulsionConfig) -> float:
    """Wall time of one :func:`repulse` call, seconds."""
    start = time.perf_counter()
    repulse(scene, cfg)
    return time.perf_counter() - start


def quantile(values: Sequence[float], q: float) -> float:
    """The q-quantile (linear interpolation) of ``values``; nan if empty."""
    return float(np.quantile(np.asarray(values), q)) if values else float("nan")


def machine() -> str:
    """One line: platform, CPU model, core count, torch version."""
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{platform.platform()}; CPU {cpu} x {os.cpu_count()}; Python "
        f"{platform.python_version()}; torch {torch.__version__}"
    )


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def ms(seconds: float) -> str:
    return f"{1e3 * seconds:.2f}" if seconds < 0.1 else f"{1e3 * seconds:.0f}"


@dataclass
class MethodRecord:
    """Per-scene outcomes of one method on a set of scenes (lists in scene order).

    translation and depth in metres; seconds per scene; converged flags; steps (iterations or
    physics steps)."""

    seconds: list[float] = field(default_factory=list)
    translation: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    converged: list[bool] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    depth: list[float] = field(default_factory=list)
    sq_depth: list[float] = field(default_factory=list)
    build: list[float] = field(default_factory=list)

    def record_poses(self, scene: SceneBatch, positions: torch.Tensor, quats: torch.Tensor) -> None:
        """The remaining overlap of ``scene`` at these (1, N, ·) poses: fcl on the true boxes
        and cylinders, and between the superquadrics at CHECK_VOXEL."""
        moved = scene.with_poses(positions, quats)
        self.depth.append(fcl_max_penetration(moved))
        self.sq_depth.append(superquadric_depth(moved))


def superquadric_depth(scene_one: SceneBatch) -> float:
    """Deepest penetration between the superquadrics of one scene, metres, on CHECK_VOXEL
    voxels (float64)."""
    # upright_snap=0: tilted shapes are measured as they are (torch), not snapped upright.
    report = PenetrationMeasure(CHECK_VOXEL, upright_snap=0.0)(scene_one.to(torch.float64))
    return float(report.scene_max_depth()[0])


def one_scene(batch: SceneBatch, b: int) -> SceneBatch:
    return batch.select(slice(b, b + 1))


def run_ours(scenes: list[SceneBatch], cfg: RepulsionConfig, repeats: int) -> MethodRecord:
    """Repulse each scene alone ``repeats`` times; keep the median time and the outcome."""
    record = MethodRecord()
    for s in scenes:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = repulse(s, cfg)
            times.append(time.perf_counter() - start)
        record.seconds.append(statistics.median(times))
        record.translation.append(
            planar_translation(s.positions[0], result.positions[0], s.mask[0])
        )
        record.yaw.append(float(result.displacement[0, :, 2].abs().sum()))
        record.converged.append(bool(result.converged[0]))
        record.steps.append(int(result.iterations[0]))
        record.record_poses(s, result.positions, result.quaternions)
    return record


def run_loop(scenes: list[SceneBatch], cfg: RepulsionConfig) -> MethodRecord:
    """The Algorithm-1 loop transcription on each scene, once."""
    record = MethodRecord()
    for s in scenes:
        start = time.perf_counter()
        result = algorithm1_loop(s, cfg)
        record.seconds.append(time.perf_counter() - start)
        record.translation.append(planar_translation(s.positions[0], result.positions, s.mask[0]))
        record.yaw.append(float(result.displacement[:, 2].abs().sum()))
        record.converged.append(result.converged)
        record.steps.append(result.iterations)
        record.record_poses(s, result.positions[None], result.quaternions[None])
    return record


def run_mujoco(scenes: list[SceneBatch]) -> MethodRecord:
    """MuJoCo depenetration of each scene; time = MJCF build + compile + stepping."""
    record = MethodRecord()
    for s in scenes:
        result = mujoco_depenetrate(s)
        record.seconds.append(result.seconds)
        record.build.append(result.build_seconds)
        record.translation.append(planar_translation(s.positions[0], result.positions, s.mask[0]))
        record.yaw.append(float("nan"))
        record.converged.append(result.separated)
        record.steps.append(result.steps)
        record.record_poses(s, result.positions[None], result.quaternions[None])
    return record


def median_ratio(baseline: Sequence[float], ours: Sequence[float]) -> float:
    """Median over the common scenes of baseline time / our time."""
    count = min(len(baseline), len(ours))
    return statistics.median(baseline[k] / ours[k] for k in range(count)) if count else float("nan")


@dataclass
class Bound:
    """fcl bounds of a scene set (metres per scene): pair sum, matching bound, initial depth
    (fcl and between the superquadrics)."""

    pair_sum: list[float]
    matching: list[float]
    initial_depth: list[float]
    initial_sq_depth: list[float]


def bounds(scenes: list[SceneBatch]) -> Bound:
    return Bound(
        [minimum_separating_translation(s) for s in scenes],
        [matching_separation_bound(s) for s in scenes],
        [fcl_max_penetration(s) for s in scenes],
        [superquadric_depth(s) for s in scenes],
    )


def latency_section(
    sizes: Sizes,
) -> tuple[
    str,
    dict[tuple[int, float, int], MethodRecord],
    dict[int, tuple[MethodRecord, MethodRecord, MethodRecord, Bound]],
]:
    """Table (a); also returns our records per (objects, voxel, threads) and, per object count,
    the MuJoCo record, the loop record at 5 mm / 1 thread and the fcl bounds, for table (c)."""
    rows = []
    ours_records: dict[tuple[int, float, int], MethodRecord] = {}
    extra: dict[int, tuple[MethodRecord, MethodRecord, MethodRecord, Bound]] = {}
    for n in OBJECT_COUNTS:
        batch = random_scenes(sizes.scenes, SceneSpec(min_objects=n, max_objects=n), seed_for(n))
        scenes = [one_scene(batch, b) for b in range(sizes.scenes)]
        mujoco_depenetrate(scenes[0])  # warm-up
        mj = run_mujoco(scenes)
        loop_5mm_1t = MethodRecord()
        for threads in THREADS:
            torch.set_num_threads(threads)
            for voxel in VOXEL_SIZES:
                cfg = RepulsionConfig(voxel_size=voxel)
                repulse(scenes[0], cfg)  # warm-up
                algorithm1_loop(scenes[0], cfg)
                meter = OtherLoad()
                ours = run_ours(scenes, cfg, sizes.repeats)
                ours_load = meter.cores()
                loop = run_loop(scenes[: sizes.loop_scenes], cfg)
                ours_records[(n, voxel, threads)] = ours
                if threads == 1 and voxel == VOXEL_SIZES[0]:
                    loop_5mm_1t = loop
                rows.append(
                    [
                        str(n),
                        f"{1e3 * voxel:.0f}",
                        str(threads),
                        ms(quantile(ours.seconds, 0.5)),
                        ms(quantile(ours.seconds, 0.9)),
                        f"{statistics.median(ours.steps):.0f}",
                        ms(quantile(loop.seconds, 0.5)),
                        f"{median_ratio(loop.seconds, ours.seconds):.1f}",
                        ms(quantile(mj.seconds, 0.5)),
                        f"{median_ratio(mj.seconds, ours.seconds):.2f}",
                        f"{ours_load:.2f}",
                    ]
                )
                print(f"  done: {n} objects, {1e3 * voxel:.0f} mm, {threads} thread(s)", flush=True)
        torch.set_num_threads(1)
        thesis = run_ours(scenes, THESIS_RULE, 1)
        extra[n] = (mj, loop_5mm_1t, thesis, bounds(scenes))
    header = [
        "objects",
        "voxel mm",
        "threads",
        "ours p50 ms",
        "ours p90 ms",
        "ours iters p50",
        f"loop p50 ms ({sizes.loop_scenes} sc.)",
        "loop / ours",
        "MuJoCo p50 ms",
        "MuJoCo / ours",
        "other load (cores)",
    ]
    return table(header, rows), ours_records, extra


def throughput_section(
    sizes: Sizes, loop_seconds: Sequence[float]
) -> tuple[str, float, SceneBatch, RepulsionResult | None]:
    """Table (b) for 4-object scenes at 5 mm; returns it, the best batched rate, and the largest
    batch with its result (for table (c))."""
    cfg = RepulsionConfig()
    largest = max(sizes.batches)
    pool = random_scenes(largest, SceneSpec(min_objects=4, max_objects=4), seed=2024)
    rows = []
    best_batched = 0.0
    last: RepulsionResult | None = None
    loop_rate = len(loop_seconds) / sum(loop_seconds) if loop_seconds else float("nan")
    for threads in THREADS:
        torch.set_num_threads(threads)
        repulse(pool.select(slice(0, 8)), cfg)  # warm-up
        for size in sizes.batches:
            meter = OtherLoad()
            if size == 1:
                count = min(max(8, sizes.scenes), largest)
                singles = [one_scene(pool, b) for b in range(count)]
                total = sum(time_repulse(s, cfg) for s in singles)
                rates = [count / total]
                note = f"{count} scenes one by one"
            else:
                rates = []
                chunks = max(1, min(3, largest // size))
                for rep in range(sizes.batch_repeats):
                    for c in range(chunks):
                        sub = pool.select(slice(c * size, (c + 1) * size))
                        start = time.perf_counter()
                        result = repulse(sub, cfg)
                        rates.append(size / (time.perf_counter() - start))
                        if size == largest and rep == 0 and threads == THREADS[0]:
                            last = result
                note = f"median of {len(rates)} runs"
                best_batched = max(best_batched, statistics.median(rates))
            rate = statistics.median(rates)
            rows.append(
                [
                    str(size),
                    str(threads),
                    f"{rate:.0f}",
                    f"{1e3 / rate:.2f}",
                    f"{loop_rate:.1f}",
                    f"{rate / loop_rate:.1f}",
                    note,
                    f"{meter.cores():.2f}",
                ]
            )
            print(f"  done: batch {size}, {threads} thread(s)", flush=True)
    header = [
        "batch",
        "threads",
        "ours scenes/s",
        "ours ms/scene",
        "loop scenes/s*",
        "ours / loop",
        "runs",
        "other load (cores)",
    ]
    return table(header, rows), best_batched, pool, last


def tilt_section(sizes: Sizes, upright: MethodRecord) -> str:
    """Table (e): the 4-object latency scenes (5 mm, 1 thread) with every object tilted by each
    of TILTS, beside ``upright``, ours on the same scenes upright."""
    cfg = RepulsionConfig()
    batch = random_scenes(sizes.scenes, SceneSpec(min_objects=4, max_objects=4), seed_for(4))
    torch.set_num_threads(1)
    rows = []
    upright_p50 = quantile(upright.seconds, 0.5)
    for tilt in TILTS:
        tilted = tilted_scenes(batch, tilt, seed=seed_for(4) + 1)
        scenes = [one_scene(tilted, b) for b in range(sizes.scenes)]
        snapped = [
            bool((tilt * s.sizes.norm(dim=-1)[s.mask] <= cfg.upright_snap).all()) for s in scenes
        ]
        largest = tilt * float(batch.sizes.norm(dim=-1)[batch.mask].max())
        repulse(scenes[0], cfg)  # warm-up
        meter = OtherLoad()
        ours = run_ours(scenes, cfg, sizes.repeats)
        p50 = quantile(ours.seconds, 0.5)
        rows.append(
            [
                f"{1e3 * tilt:g}",
                f"{1e6 * largest:.1f}",
                f"compiled {sum(snapped)}/{len(snapped)}",
                ms(p50),
                f"{p50 / upright_p50:.2f}",
                f"{statistics.median(ours.steps):.0f}",
                f"{1e3 * max(ours.sq_depth):.2f}",
                f"{1e3 * max(upright.sq_depth):.2f}",
                f"{float(np.mean(ours.translation)) / float(np.mean(upright.translation)):.3f}",
                f"{meter.cores():.2f}",
            ]
        )
        print(f"  done: tilt {1e3 * tilt:g} mrad", flush=True)
    header = [
        "tilt mrad",
        "largest θ‖a‖ µm",
        "path (scenes)",
        "ours p50 ms",
        "p50 / upright p50",
        "iters p50",
        "SQ depth left max mm (tilted shapes)",
        "upright max mm",
        "Σ‖Δxy‖ / upright's",
        "other load (cores)",
    ]
    return table(header, rows)


def quality_rows(
    name: str, record: MethodRecord, bound: Bound, count: int | None = None
) -> list[str]:
    """One row of table (c) for ``record`` on the first ``count`` scenes of ``bound``."""
    k = len(record.translation) if count is None else count
    translation = float(np.mean(record.translation[:k]))
    pair_sum = float(np.mean(bound.pair_sum[:k]))
    matching = float(np.mean(bound.matching[:k]))
    yaw = [v for v in record.yaw[:k] if not np.isnan(v)]
    return [
        name,
        str(k),
        f"{1e3 * translation:.1f}",
        f"{1e3 * pair_sum:.1f}",
        f"{1e3 * matching:.1f}",
        f"{translation / matching:.2f}" if matching > 0 else "-",
        f"{np.degrees(np.mean(yaw)):.1f}" if yaw else "-",
        f"{np.mean(record.converged[:k]):.2f}",
        f"{statistics.median(record.steps[:k]):.0f}",
        f"{1e3 * quantile(record.sq_depth[:k], 0.5):.2f}",
        f"{1e3 * quantile(record.sq_depth[:k], 0.99):.2f}",
        f"{1e3 * max(record.sq_depth[:k]):.2f}",
        f"{1e3 * quantile(record.depth[:k], 0.5):.2f}",
        f"{1e3 * max(record.depth[:k]):.2f}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="few scenes, batch ≤ 256 (< 1 min)")
    args = parser.parse_args()
    sizes = QUICK if args.quick else FULL
    started = time.perf_counter()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"# Repulsion benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    print(f"- command: python bench/repulsion.py{' --quick' if args.quick else ''}")
    print(f"- torch threads: {THREADS} (torch.set_num_threads); MuJoCo {mujoco_version()}")
    print(f"- ours: {RepulsionConfig()} (voxel_size varied)\n")

    print("Running latency ...", flush=True)
    latency, ours_records, extra = latency_section(sizes)
    loop_4 = extra[4][1]
    print(f"  load average after latency: {os.getloadavg()}", flush=True)
    print("Running throughput ...", flush=True)
    throughput, best_batched, pool, last = throughput_section(sizes, loop_4.seconds)

    print("Running tilted scenes ...", flush=True)
    tilted = tilt_section(sizes, ours_records[(4, 0.005, 1)])

    print("Running quality ...", flush=True)
    quality: list[list[str]] = []
    thesis_p50: dict[int, float] = {}
    all_sq_depth: list[float] = []
    motion_ratio: list[float] = []
    speedup: dict[int, float] = {}
    for n in OBJECT_COUNTS:
        mj, loop, thesis, bound = extra[n]
        ours = ours_records[(n, 0.005, 1)]
        count = len(bound.pair_sum)
        initial = MethodRecord(
            translation=[0.0] * count, yaw=[0.0] * count,
            converged=[d == 0 for d in bound.initial_sq_depth], steps=[0] * count,
            depth=bound.initial_depth, sq_depth=bound.initial_sq_depth,
        )  # fmt: skip
        quality.append(quality_rows(f"{n} obj: before (input)", initial, bound))
        quality.append(quality_rows(f"{n} obj: ours", ours, bound))
        quality.append(quality_rows(f"{n} obj: ours, thesis rule", thesis, bound))
        quality.append(quality_rows(f"{n} obj: loop (thesis rule)", loop, bound))
        quality.append(quality_rows(f"{n} obj: MuJoCo", mj, bound))
        thesis_p50[n] = quantile(thesis.seconds, 0.5)
        all_sq_depth += ours.sq_depth
        motion_ratio.append(float(np.mean(ours.translation)) / float(np.mean(bound.matching)))
        speedup[n] = median_ratio(mj.seconds, ours.seconds)
    result = last
    if result is not None:
        size = max(sizes.batches)
        scenes = [one_scene(pool, b) for b in range(size)]
        big = MethodRecord()
        for b, s in enumerate(scenes):
            big.translation.append(
                planar_translation(s.positions[0], result.positions[b], s.mask[0])
            )
            big.yaw.append(float(result.displacement[b, :, 2].abs().sum()))
            big.converged.append(bool(result.converged[b]))
            big.steps.append(int(result.iterations[b]))
            big.record_poses(s, result.positions[b : b + 1], result.quaternions[b : b + 1])
        big_bound = bounds(scenes)
        initial = MethodRecord(
            translation=[0.0] * size, yaw=[0.0] * size,
            converged=[d == 0 for d in big_bound.initial_sq_depth], steps=[0] * size,
            depth=big_bound.initial_depth, sq_depth=big_bound.initial_sq_depth,
        )  # fmt: skip
        quality.append(quality_rows(f"4 obj ×{size}: before", initial, big_bound))
        quality.append(quality_rows(f"4 obj ×{size}: ours (batched)", big, big_bound))

    p50_single = quantile(ours_records[(4, 0.005, 1)].seconds, 0.5)
    print("\n## (a) Latency per scene (one scene per call)\n")
    print(latency)
    print(
        f"\nOurs: {sizes.scenes} scenes per row, each timed {sizes.repeats}× (median kept); "
        f"p50/p90 over scenes. Loop (Algorithm 1 transcribed, Python loops over objects, dense "
        f"over voxels) on the first {sizes.loop_scenes} of the same scenes, once each. MuJoCo "
        f"(MJCF build + compile + steps until no object contact deeper than 0.5 mm; "
        f"single-threaded, no voxels; MJCF build + compile alone p50 "
        f"{1e3 * quantile(extra[4][0].build, 0.5):.1f} ms at 4 objects) on all "
        f"{sizes.scenes} scenes, once; the same MuJoCo "
        f"numbers repeat across voxel sizes and threads. Ratios: median over common scenes of "
        f"baseline time / our time (> 1: ours faster). 'other load': average CPU use of other "
        f"processes while ours was timed (from /proc/stat), in cores of 2."
    )
    print("\n## (b) Throughput, 4-object scenes, voxel 5 mm\n")
    print(throughput)
    print(
        f"\n*Loop scenes/s estimated from the {len(loop_4.seconds)} 4-object latency scenes "
        f"at 5 mm, 1 thread (it handles one scene at a time: count / total time)."
    )
    print("\n## (c) Quality (voxel 5 mm, 1 thread)\n")
    print(
        table(
            [
                "method",
                "scenes",
                "Σ‖Δxy‖ mm",
                "fcl Σpair depth mm",
                "fcl matching bound mm",
                "Σ‖Δxy‖ / bound",
                "Σ|Δyaw| deg",
                "separated",
                "steps p50",
                "SQ depth left p50 mm",
                "p99",
                "max",
                "fcl depth left p50 mm",
                "max",
            ],
            quality,
        )
    )
    print(
        "\nΣ‖Δxy‖: mean over scenes of the total planar distance the object centres moved. "
        "fcl Σpair depth: Σ over penetrating pairs of the exact (python-fcl, true box/cylinder) "
        "penetration depth; fcl matching bound: the strict lower bound (maximum-weight matching "
        "of pair depths). Both bound pure translations; ours and the loop also turn objects "
        "(Σ|Δyaw|). 'separated': ours, converged by its stopping rule (default: no surface "
        "sample deeper than 1 mm; thesis rule: deepest voxel centre ≤ 5 mm); MuJoCo: no "
        "contact deeper than 0.5 mm. 'SQ depth left': the deepest penetration between the "
        f"superquadrics after the method, on {1e3 * CHECK_VOXEL:.0f} mm voxels of every object "
        "(independent of the surface samples ours stops on); 'fcl depth left': between the true "
        "boxes and cylinders, whose edges the superquadrics (exponent 0.2) round off by a few mm, "
        "so it stays above the SQ depth. Thesis-rule p50 latency (1 thread): "
        + ", ".join(f"{ms(v)} ms at {n} objects" for n, v in thesis_p50.items())
        + "."
    )
    print("\n## (e) Tilted objects, 4-object scenes, voxel 5 mm, 1 thread\n")
    print(tilted)
    print(
        f"\nThe scenes of table (a) at 4 objects, every object tilted by the given angle about a "
        f"random horizontal axis. An object tilted by θ with θ‖a‖ ≤ upright_snap "
        f"({1e3 * RepulsionConfig().upright_snap:g} mm) is repulsed upright by the compiled "
        f"kernels (its surface moved by at most that; the answer keeps its tilt); a scene with "
        f"one tilted more takes the torch path. 'SQ depth left' is measured on the tilted "
        f"shapes ({1e3 * CHECK_VOXEL:.0f} mm voxels, torch, no snap)."
    )
    best_label = f"best of batch {', '.join(str(b) for b in sizes.batches if b > 1)}"
    p99_depth = quantile(all_sq_depth, 0.99)
    worst_motion = max(motion_ratio)
    slowest = min(speedup.values())

    def met(ok: bool) -> str:
        return "yes" if ok else "no"

    print("\n## (d) Targets\n")
    print(
        table(
            ["target", "measured", "target value", "measured / target", "met"],
            [
                [
                    "p50 latency, one 4-object scene, 1 thread, 5 mm",
                    f"{1e3 * p50_single:.2f} ms",
                    "≤ 2 ms",
                    f"{p50_single / TARGET_LATENCY_S:.2f}×",
                    met(p50_single <= TARGET_LATENCY_S),
                ],
                [
                    f"throughput, 4-object scenes, {best_label}, 1–2 threads",
                    f"{best_batched:.0f} scenes/s",
                    "≥ 2000 scenes/s",
                    f"{best_batched / TARGET_THROUGHPUT:.2f}×",
                    met(best_batched >= TARGET_THROUGHPUT),
                ],
                [
                    f"SQ depth left, p99 over {len(all_sq_depth)} scenes of 2–8 objects",
                    f"{1e3 * p99_depth:.2f} mm",
                    "≤ 1 mm",
                    f"{p99_depth / TARGET_DEPTH:.2f}×",
                    met(p99_depth <= TARGET_DEPTH),
                ],
                [
                    "Σ‖Δxy‖ / fcl matching bound, worst object count",
                    f"{worst_motion:.2f}",
                    f"≤ {TARGET_MOTION}",
                    f"{worst_motion / TARGET_MOTION:.2f}×",
                    met(worst_motion <= TARGET_MOTION),
                ],
                [
                    "MuJoCo time / ours, slowest object count (ours leaves less depth)",
                    f"{slowest:.1f}×",
                    "≥ 3×",
                    f"{slowest / 3:.2f}×",
                    met(slowest >= 3),
                ],
            ],
        )
    )
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


def mujoco_version() -> str:
    import mujoco

    return str(mujoco.__version__)


if __name__ == "__main__":
    main()
