"""Benchmark of the compiled repulsion loop against the torch analytic path, in one process.

Run: ``python bench/repulsion_kernel.py [--quick]``. Prints Markdown tables:

(a) latency of one scene per call at 1 thread for 2, 3, 4 and 8 objects: the torch analytic path
    (:func:`sqpd.models.repulsion.repulse`, ``differentiable=False``) beside the kernel
    (:func:`sqpd.models.repulsion_kernel.repulse_upright`), p50 and p90 over scenes, with the
    ratio torch / kernel and how closely the kernel's poses follow the torch path's;
(b) throughput (scenes/s) of batches of 1024 4-object scenes at 1 and 2 threads (numba and
    torch thread counts set alike), both paths;
(c) the targets (p50 ≤ 2 ms for one 4-object scene on one thread; ≥ 2000 scenes/s batched on
    two threads), with measured / target.

Scenes are those of ``bench/repulsion.py``: :func:`sqpd.models.scene_builder.random_scenes` with
fixed seeds, exactly n objects (penetration 2–20 mm as placed), float32, and the voxel loop
alone (``RepulsionConfig(stopping="voxel", tolerance=0.005)``, 5 mm voxels): the kernel replaces
that loop, not the surface stage :func:`~sqpd.models.repulsion.repulse` runs after it by default.
Both paths are warmed up first (the kernel's first call loads or compiles its numba code; that
time is printed). Times are wall-clock (``time.perf_counter``). About 20 s on 2 cores
(``--quick``: 5 s).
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

from bench.repulsion import (
    TARGET_LATENCY_S,
    TARGET_THROUGHPUT,
    OtherLoad,
    machine,
    ms,
    one_scene,
    quantile,
    seed_for,
    table,
)
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.repulsion_kernel import PARALLEL_MIN_SCENES, repulse_upright
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

OBJECT_COUNTS = (2, 3, 4, 8)
THREADS = (1, 2)
THROUGHPUT_SEED = 2024
#: The voxel loop alone, to the thesis's 5 mm (repulse's default then runs a surface stage, which
#: the kernel does not replace): the torch path timed is repulsion._repulse_analytic.
VOXEL_STAGE = RepulsionConfig(stopping="voxel", tolerance=0.005)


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

Method = Callable[[SceneBatch, RepulsionConfig], RepulsionResult]


def torch_path(scene: SceneBatch, config: RepulsionConfig) -> RepulsionResult:
    return repulse(scene, config)


def kernel_path(scene: SceneBatch, config: RepulsionConfig) -> RepulsionResult:
    tolerance = torch.full((scene.num_scenes,), config.tolerance, dtype=scene.dtype)
    result = repulse_upright(scene, config, config.balance, tolerance)
    if result is None:
        raise RuntimeError("the benchmark scenes are upright, the kernel must take them")
    return result


def set_threads(threads: int) -> None:
    torch.set_num_threads(threads)
    numba.set_num_threads(threads)


def seconds_per_scene(
    method: Method, scene: SceneBatch, cfg: RepulsionConfig, repeats: int
) -> float:
    """Median wall time of ``repeats`` calls, seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        method(scene, cfg)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def agreement(ours: RepulsionResult, reference: RepulsionResult) -> tuple[float, float]:
    """Largest |Δ position| (metres) between two results, and the fraction of scenes whose
    iteration counts agree."""
    gap = float((ours.positions - reference.positions).abs().max())
    same = float((ours.iterations == reference.iterations).double().mean())
    return gap, same


def latency_section(sizes: Sizes, cfg: RepulsionConfig) -> tuple[str, float, float]:
    """Table (a); also returns the 4-object p50 of the kernel and of the torch path, seconds."""
    set_threads(1)
    rows = []
    p50 = {"kernel": float("nan"), "torch": float("nan")}
    for n in OBJECT_COUNTS:
        batch = random_scenes(sizes.scenes, SceneSpec(min_objects=n, max_objects=n), seed_for(n))
        scenes = [one_scene(batch, b) for b in range(sizes.scenes)]
        for method in (torch_path, kernel_path):  # warm-up
            method(scenes[0], cfg)
        meter = OtherLoad()
        ours = [seconds_per_scene(kernel_path, s, cfg, sizes.repeats) for s in scenes]
        theirs = [seconds_per_scene(torch_path, s, cfg, sizes.repeats) for s in scenes]
        load = meter.cores()
        gaps, same = [], []
        for s in scenes:
            gap, agree = agreement(kernel_path(s, cfg), torch_path(s, cfg))
            gaps.append(gap)
            same.append(agree)
        if n == 4:
            p50 = {"kernel": quantile(ours, 0.5), "torch": quantile(theirs, 0.5)}
        ratios = [t / o for t, o in zip(theirs, ours, strict=True)]
        rows.append(
            [
                str(n),
                ms(quantile(theirs, 0.5)),
                ms(quantile(theirs, 0.9)),
                ms(quantile(ours, 0.5)),
                ms(quantile(ours, 0.9)),
                f"{statistics.median(ratios):.1f}",
                f"{1e6 * max(gaps):.2f}",
                f"{statistics.mean(same):.2f}",
                f"{load:.2f}",
            ]
        )
        print(f"  done: {n} objects", flush=True)
    header = [
        "objects",
        "torch p50 ms",
        "torch p90 ms",
        "kernel p50 ms",
        "kernel p90 ms",
        "torch / kernel",
        "max |Δpos| µm",
        "same iterations",
        "other load (cores)",
    ]
    return table(header, rows), p50["kernel"], p50["torch"]


def throughput_section(sizes: Sizes, cfg: RepulsionConfig) -> tuple[str, dict[int, float]]:
    """Table (b); also returns the kernel's scenes/s per thread count."""
    pool = random_scenes(sizes.batch, SceneSpec(min_objects=4, max_objects=4), THROUGHPUT_SEED)
    rows = []
    best: dict[int, float] = {}
    for threads in THREADS:
        set_threads(threads)
        rates: dict[str, float] = {}
        meter = OtherLoad()
        for name, method in (("torch", torch_path), ("kernel", kernel_path)):
            method(pool.select(slice(0, 2 * PARALLEL_MIN_SCENES)), cfg)  # warm-up, both variants
            seconds = seconds_per_scene(method, pool, cfg, sizes.batch_repeats)
            rates[name] = sizes.batch / seconds
        best[threads] = rates["kernel"]
        rows.append(
            [
                str(sizes.batch),
                str(threads),
                f"{rates['torch']:.0f}",
                f"{rates['kernel']:.0f}",
                f"{1e3 / rates['kernel']:.3f}",
                f"{rates['kernel'] / rates['torch']:.1f}",
                f"{meter.cores():.2f}",
            ]
        )
        print(f"  done: batch {sizes.batch}, {threads} thread(s)", flush=True)
    header = [
        "batch",
        "threads",
        "torch scenes/s",
        "kernel scenes/s",
        "kernel ms/scene",
        "kernel / torch",
        "other load (cores)",
    ]
    return table(header, rows), best


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer scenes, batch 256")
    args = parser.parse_args()
    sizes = QUICK if args.quick else FULL
    cfg = VOXEL_STAGE
    started = time.perf_counter()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"# Repulsion kernel benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}; numba {numba.__version__}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    print(f"- command: python bench/repulsion_kernel.py{' --quick' if args.quick else ''}")
    print(f"- config: {cfg}; kernel parallel over scenes from {PARALLEL_MIN_SCENES} scenes")
    first = random_scenes(1, SceneSpec(min_objects=4, max_objects=4), seed=0)
    start = time.perf_counter()
    kernel_path(first, cfg)
    loaded = time.perf_counter() - start
    print(f"- kernel's first call (numba cache load or compile): {loaded:.2f} s\n")

    print("Running latency ...", flush=True)
    latency, kernel_p50, torch_p50 = latency_section(sizes, cfg)
    print("Running throughput ...", flush=True)
    throughput, rates = throughput_section(sizes, cfg)

    print("\n## (a) Latency, one scene per call, 1 thread\n")
    print(latency)
    print(
        f"\n{sizes.scenes} scenes per row, each timed {sizes.repeats}× (median kept); p50/p90 "
        f"over scenes. 'torch / kernel': median over scenes of the per-scene time ratio. "
        f"'max |Δpos|': largest difference of the returned positions (the scenes are float32: "
        f"the torch path rounds every step to float32, the kernel runs in float64). 'other "
        f"load': CPU use of other processes while timing, cores."
    )
    print(f"\n## (b) Throughput, batches of {sizes.batch} 4-object scenes\n")
    print(throughput)
    print(
        f"\nOne call per batch, median of {sizes.batch_repeats} calls. Thread counts set with "
        f"torch.set_num_threads and numba.set_num_threads (numba threading layer "
        f"{numba.np.ufunc.threading_layer()}); 2-thread numbers need the second core free ('other "
        f"load' near 0)."
    )
    print("\n## (c) Targets\n")
    rate = rates.get(2, float("nan"))
    print(
        table(
            ["target", "measured", "target value", "measured / target", "met", "torch path"],
            [
                [
                    "p50 latency, one 4-object scene, 1 thread",
                    f"{1e3 * kernel_p50:.2f} ms",
                    "≤ 2 ms",
                    f"{kernel_p50 / TARGET_LATENCY_S:.2f}×",
                    "yes" if kernel_p50 <= TARGET_LATENCY_S else "no",
                    f"{1e3 * torch_p50:.2f} ms",
                ],
                [
                    f"throughput, batch {sizes.batch} of 4-object scenes, 2 threads",
                    f"{rate:.0f} scenes/s",
                    "≥ 2000 scenes/s",
                    f"{rate / TARGET_THROUGHPUT:.2f}×",
                    "yes" if rate >= TARGET_THROUGHPUT else "no",
                    "",
                ],
            ],
        )
    )
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
