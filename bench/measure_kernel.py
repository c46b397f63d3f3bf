"""Benchmark of the compiled penetration measurement against the torch one, in one process.

Run: ``python bench/measure_kernel.py [--quick]``. Prints Markdown tables:

(a) latency of one 4-object scene per call at 1 thread, 5 mm and 2 mm voxels: the torch
    measurement (:func:`sqpd.models.penetration.measure_penetration`) beside the kernel
    (:func:`sqpd.models.measure_kernel.measure_upright`), p50 and p90 over scenes, the ratio
    torch / kernel, and how closely the kernel's figures follow the torch ones;
(b) throughput (scenes/s) of batches of 4-object scenes at 1 and 2 threads (numba and torch
    thread counts set alike): the kernel on 1024 scenes; torch on 1024 scenes at 5 mm, on 64 at
    2 mm (1024 scenes at 2 mm hold 280 M voxels, some 7 GB for torch);
(c) the target (p50 of a 2 mm measurement of one 4-object scene on one thread well under 1 ms;
    the torch path takes some 57 ms), with measured / target.

Scenes are those of ``bench/repulsion.py``: :func:`sqpd.models.scene_builder.random_scenes` with
fixed seeds, exactly 4 objects (penetration 2–20 mm as placed), float32, measured as
:data:`~sqpd.models.measurement.MEASUREMENT` measures (normalised depth) unless a row says
otherwise. Both paths are warmed up first (the kernel's first call loads or compiles its numba
code; that time is printed). Times are wall-clock (``time.perf_counter``). About 1 minute on
2 cores (``--quick``: 25 s).
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numba
import numba.np.ufunc
import torch

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.repulsion import OtherLoad, machine, ms, one_scene, quantile, seed_for, table
from sqpd.models.configs import Distance
from sqpd.models.measure_kernel import PARALLEL_MIN_SCENES, measure_upright
from sqpd.models.measurement import MEASUREMENT
from sqpd.models.penetration import PenetrationReport, measure_penetration
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

OBJECTS = 4
THREADS = (1, 2)
THROUGHPUT_SEED = 2024
#: (voxel size, distance) of the latency rows.
LATENCY_ROWS: tuple[tuple[float, Distance], ...] = (
    (0.005, MEASUREMENT.distance),
    (0.002, MEASUREMENT.distance),
    (0.002, "radial"),
)
#: The goal: a 2 mm measurement of one 4-object scene on one thread well under 1 ms.
TARGET_LATENCY_S = 0.001
TARGET_VOXEL = 0.002
#: Torch's batch at 2 mm in the throughput table (see the module docstring).
TORCH_BATCH_2MM = 64


@dataclass(frozen=True)
class Sizes:
    """How much to run: scenes per latency row, timed runs per scene (median kept), the
    throughput batch size and timed runs per batch (median kept)."""

    scenes: int
    repeats: int
    batch: int
    batch_repeats: int


FULL = Sizes(scenes=30, repeats=3, batch=1024, batch_repeats=3)
QUICK = Sizes(scenes=10, repeats=2, batch=256, batch_repeats=2)

Method = Callable[[SceneBatch, float, Distance], PenetrationReport]


def torch_path(scene: SceneBatch, voxel_size: float, distance: Distance) -> PenetrationReport:
    return measure_penetration(scene, voxel_size, distance)


def kernel_path(scene: SceneBatch, voxel_size: float, distance: Distance) -> PenetrationReport:
    report = measure_upright(scene, voxel_size, distance)
    if report is None:
        raise RuntimeError("the benchmark scenes are upright, the kernel must take them")
    return report


def set_threads(threads: int) -> None:
    torch.set_num_threads(threads)
    numba.set_num_threads(threads)


def seconds_per_call(
    method: Method, scene: SceneBatch, voxel_size: float, distance: Distance, repeats: int
) -> float:
    """Median wall time of ``repeats`` calls, seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        method(scene, voxel_size, distance)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def agreement(ours: PenetrationReport, reference: PenetrationReport) -> tuple[float, float]:
    """Largest |Δ ratio| and |Δ max_depth| (metres) between two reports."""
    ratio = float((ours.ratio - reference.ratio).abs().max())
    depth = float((ours.max_depth - reference.max_depth).abs().max())
    return ratio, depth


def latency_section(sizes: Sizes) -> tuple[str, float, float]:
    """Table (a); also returns the kernel's and torch's p50 at the target voxel, seconds."""
    set_threads(1)
    batch = random_scenes(
        sizes.scenes, SceneSpec(min_objects=OBJECTS, max_objects=OBJECTS), seed_for(OBJECTS)
    )
    scenes = [one_scene(batch, b) for b in range(sizes.scenes)]
    rows = []
    p50 = {"kernel": float("nan"), "torch": float("nan")}
    for voxel_size, distance in LATENCY_ROWS:
        for method in (torch_path, kernel_path):  # warm-up
            method(scenes[0], voxel_size, distance)
        meter = OtherLoad()
        ours = [
            seconds_per_call(kernel_path, s, voxel_size, distance, sizes.repeats) for s in scenes
        ]
        theirs = [
            seconds_per_call(torch_path, s, voxel_size, distance, sizes.repeats) for s in scenes
        ]
        load = meter.cores()
        gaps = [
            agreement(kernel_path(s, voxel_size, distance), torch_path(s, voxel_size, distance))
            for s in scenes
        ]
        if voxel_size == TARGET_VOXEL and distance == MEASUREMENT.distance:
            p50 = {"kernel": quantile(ours, 0.5), "torch": quantile(theirs, 0.5)}
        ratios = [t / o for t, o in zip(theirs, ours, strict=True)]
        rows.append(
            [
                f"{1e3 * voxel_size:g}",
                distance,
                ms(quantile(theirs, 0.5)),
                ms(quantile(theirs, 0.9)),
                f"{1e3 * quantile(ours, 0.5):.3f}",
                f"{1e3 * quantile(ours, 0.9):.3f}",
                f"{statistics.median(ratios):.0f}",
                f"{max(g[0] for g in gaps):.1e}",
                f"{1e6 * max(g[1] for g in gaps):.3f}",
                f"{load:.2f}",
            ]
        )
        print(f"  done: {1e3 * voxel_size:g} mm, {distance}", flush=True)
    header = [
        "voxel mm",
        "distance",
        "torch p50 ms",
        "torch p90 ms",
        "kernel p50 ms",
        "kernel p90 ms",
        "torch / kernel",
        "max |Δratio|",
        "max |Δdepth| µm",
        "other load (cores)",
    ]
    return table(header, rows), p50["kernel"], p50["torch"]


def throughput_section(sizes: Sizes) -> str:
    """Table (b)."""
    spec = SceneSpec(min_objects=OBJECTS, max_objects=OBJECTS)
    pool = random_scenes(sizes.batch, spec, THROUGHPUT_SEED)
    distance = MEASUREMENT.distance
    rows = []
    for voxel_size in (0.005, 0.002):
        torch_pool = pool if voxel_size > TARGET_VOXEL else pool.select(slice(0, TORCH_BATCH_2MM))
        for threads in THREADS:
            set_threads(threads)
            meter = OtherLoad()
            warm = pool.select(slice(0, 2 * PARALLEL_MIN_SCENES))
            kernel_path(warm, voxel_size, distance)  # warm-up, both variants
            torch_path(warm, voxel_size, distance)
            rates = {}
            for name, method, scenes in (
                ("torch", torch_path, torch_pool),
                ("kernel", kernel_path, pool),
            ):
                seconds = seconds_per_call(
                    method, scenes, voxel_size, distance, sizes.batch_repeats
                )
                rates[name] = scenes.num_scenes / seconds
            rows.append(
                [
                    f"{1e3 * voxel_size:g}",
                    str(threads),
                    f"{torch_pool.num_scenes}",
                    f"{rates['torch']:.0f}",
                    f"{sizes.batch}",
                    f"{rates['kernel']:.0f}",
                    f"{1e3 / rates['kernel']:.3f}",
                    f"{rates['kernel'] / rates['torch']:.0f}",
                    f"{meter.cores():.2f}",
                ]
            )
            print(f"  done: {1e3 * voxel_size:g} mm, {threads} thread(s)", flush=True)
    header = [
        "voxel mm",
        "threads",
        "torch batch",
        "torch scenes/s",
        "kernel batch",
        "kernel scenes/s",
        "kernel ms/scene",
        "kernel / torch",
        "other load (cores)",
    ]
    return table(header, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer scenes, batch 256")
    args = parser.parse_args()
    sizes = QUICK if args.quick else FULL
    started = time.perf_counter()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"# Penetration measurement kernel benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}; numba {numba.__version__}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    print(f"- command: python bench/measure_kernel.py{' --quick' if args.quick else ''}")
    print(
        f"- scenes: {OBJECTS} objects, float32; measurement {MEASUREMENT}; kernel parallel "
        f"over scenes from {PARALLEL_MIN_SCENES} scenes"
    )
    first = random_scenes(1, SceneSpec(min_objects=OBJECTS, max_objects=OBJECTS), seed=0)
    start = time.perf_counter()
    kernel_path(first, MEASUREMENT.voxel_size, MEASUREMENT.distance)
    loaded = time.perf_counter() - start
    print(f"- kernel's first call (numba cache load or compile): {loaded:.2f} s\n")

    print("Running latency ...", flush=True)
    latency, kernel_p50, torch_p50 = latency_section(sizes)
    print("Running throughput ...", flush=True)
    throughput = throughput_section(sizes)

    print(f"\n## (a) Latency, one {OBJECTS}-object scene per call, 1 thread\n")
    print(latency)
    print(
        f"\n{sizes.scenes} scenes per row, each timed {sizes.repeats}× (median kept); p50/p90 "
        f"over scenes. 'torch / kernel': median over scenes of the per-scene time ratio. "
        f"'max |Δratio|', 'max |Δdepth|': largest differences of the reports (the scenes are "
        f"float32: the torch path computes every voxel centre in float32, the kernel in "
        f"float64, so a voxel within ~1e-8 m of a surface may count differently; on float64 "
        f"scenes both are exact, see tests/models/test_measure_kernel.py). 'other load': CPU "
        f"use of other processes while timing, cores."
    )
    print(f"\n## (b) Throughput, batches of {OBJECTS}-object scenes\n")
    print(throughput)
    print(
        f"\nOne call per batch, median of {sizes.batch_repeats} calls. Thread counts set with "
        f"torch.set_num_threads and numba.set_num_threads (numba threading layer "
        f"{numba.np.ufunc.threading_layer()}); 2-thread numbers need the second core free "
        f"('other load' near 0)."
    )
    print("\n## (c) Target\n")
    print(
        table(
            ["target", "measured", "target value", "measured / target", "met", "torch path"],
            [
                [
                    f"p50 latency, {1e3 * TARGET_VOXEL:g} mm, one {OBJECTS}-object scene, 1 thread",
                    f"{1e3 * kernel_p50:.3f} ms",
                    f"≪ {1e3 * TARGET_LATENCY_S:g} ms",
                    f"{kernel_p50 / TARGET_LATENCY_S:.2f}×",
                    "yes" if kernel_p50 <= TARGET_LATENCY_S / 2 else "no",
                    f"{1e3 * torch_p50:.1f} ms",
                ],
            ],
        )
    )
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
