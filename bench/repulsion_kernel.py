"""Benchmark of the compiled repulsion loop against the torch analytic path, in one process.

Run: ``python bench/repulsion_kernel.py [--quick]``. Prints Markdown tables:

(a) latency of one scene per call at 1 thread for 2, 3, 4 and 8 objects: the torch analytic path
    (:func:`sqpd.models.repulsion.repulse`, ``differentiable=False``) beside the kernel
    (:func:`sqpd.models.repulsion_kernel.repulse_upright`), p50 and p90 over scenes, with the
    ratio torch / kernel and how closely the kernel's poses follow the torch path's;
(b) throughput (scenes/s) of batches of 1024 4-object scenes at 1 and 2 threads (numba and
    torch thread counts set alike), both paths;
(c) the targets (p50 ≤ 2 ms for one 4-object scene on one thread; ≥ 2000 scenes/s batched on
    two threads), with measured / target;
(d) the surface stage alone (:func:`sqpd.models.refinement.separate` in torch beside the
    compiled :func:`sqpd.models.refinement_kernel.separate_upright`) on the scenes as the voxel
    stage hands them over (``repulse(scene, RepulsionConfig(stopping="voxel", tolerance=0.005))``),
    with repulse's default surface settings (1 mm): latency of one scene per call at 1 thread
    for 2, 4 and 8 objects, p50 and p90, and throughput (scenes/s) of the 1024 scenes of (b) at 1
    and 2 threads (torch on their first 64, a batch it can hold);
(e) the whole repulsion, :func:`~sqpd.models.repulsion.repulse` with the default config (voxel
    stage to 5 mm, surface stage to 1 mm; both compiled, in one call for these upright scenes,
    :func:`sqpd.models.upright_kernel.repulse_upright_surface`), where its time goes, and the
    targets of (c); beside it repulse with the torch surface stage (:func:`torch_surface_stage`).

Scenes are those of ``bench/repulsion.py``: :func:`sqpd.models.scene_builder.random_scenes` with
fixed seeds, exactly n objects (penetration 2–20 mm as placed), float32, and the voxel loop
alone (``RepulsionConfig(stopping="voxel", tolerance=0.005)``, 5 mm voxels): the kernel replaces
that loop, not the surface stage :func:`~sqpd.models.repulsion.repulse` runs after it by default.
Both paths are warmed up first (the kernel's first call loads or compiles its numba code; that
time is printed; so is the surface stage's first call on new shapes, which samples them).
Times are wall-clock (``time.perf_counter``). About 100 s on 2 cores (``--quick``: 30 s;
``--surface-only`` skips (a)–(c)).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from unittest import mock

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
from sqpd.models import repulsion
from sqpd.models.refinement import Separation, separate
from sqpd.models.refinement_kernel import PARALLEL_MIN_SCENES as SURFACE_PARALLEL_MIN_SCENES
from sqpd.models.refinement_kernel import separate_upright
from sqpd.models.repulsion import (
    RepulsionConfig,
    RepulsionResult,
    _repulse_analytic,
    repulse,
    surface_options,
)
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
    """The torch voxel loop itself (``repulse`` would dispatch upright scenes to the kernel)."""
    tolerance = torch.full((scene.num_scenes,), config.tolerance, dtype=scene.dtype)
    with torch.no_grad():
        return _repulse_analytic(scene, config, torch.tensor(config.balance), tolerance)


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


# The surface stage (models/refinement_kernel.py) and the whole repulsion.

#: repulse's defaults: the voxel loop to 5 mm (coarse_tolerance), the surface stage to 1 mm.
DEFAULT = RepulsionConfig()
SURFACE_OBJECT_COUNTS = (2, 4, 8)
#: Scenes of the throughput batch that the torch surface stage is timed on (its samples of 1024
#: scenes would take ~2 GB).
TORCH_SURFACE_BATCH = 64


def surface_settings(cfg: RepulsionConfig = DEFAULT) -> dict[str, Any]:
    """The settings ``repulsion._refine`` gives the surface stage."""
    return surface_options(cfg, min(max(cfg.balance, -0.999), 0.999))


def surface_tolerance(scene: SceneBatch) -> torch.Tensor:
    return torch.full((scene.num_scenes,), DEFAULT.tolerance, dtype=scene.dtype)


def after_voxel_stage(scene: SceneBatch) -> SceneBatch:
    """The scenes as repulse hands them to its surface stage: moved by the voxel loop to 5 mm."""
    voxel = repulse(scene, VOXEL_STAGE)
    return scene.with_poses(voxel.positions, voxel.quaternions)


def torch_surface(scene: SceneBatch) -> Separation:
    return separate(scene, surface_tolerance(scene), **surface_settings())


def kernel_surface(scene: SceneBatch) -> Separation:
    result = separate_upright(scene, surface_tolerance(scene), **surface_settings())
    if result is None:
        raise RuntimeError("the benchmark scenes are upright, the kernel must take them")
    return result


def no_kernel(*args: Any, **settings: Any) -> None:
    """A ``separate_upright`` (or ``repulse_upright_surface``) that takes no scene."""


@contextlib.contextmanager
def torch_surface_stage() -> Iterator[None]:
    """Inside: repulse's surface stage is torch's (``refinement.separate``), after the compiled
    voxel stage (the fused call of both stages refused)."""
    with (
        mock.patch.object(repulsion, "separate_upright", no_kernel),
        mock.patch.object(repulsion, "repulse_upright_surface", no_kernel),
    ):
        yield


def full_repulsion(scene: SceneBatch, config: RepulsionConfig = DEFAULT) -> RepulsionResult:
    """repulse with the default config."""
    return repulse(scene, config)


def median_time(method: Callable[[SceneBatch], object], scene: SceneBatch, repeats: int) -> float:
    """Median wall time of ``repeats`` calls ``method(scene)``, seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        method(scene)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def surface_latency_section(sizes: Sizes) -> str:
    """Table (d), latency part."""
    set_threads(1)
    rows = []
    for n in SURFACE_OBJECT_COUNTS:
        batch = random_scenes(sizes.scenes, SceneSpec(min_objects=n, max_objects=n), seed_for(n))
        scenes = [after_voxel_stage(one_scene(batch, b)) for b in range(sizes.scenes)]
        for s in scenes:  # warm-up: sample the shapes (torch), load the kernel
            torch_surface(s)
            kernel_surface(s)
        meter = OtherLoad()
        ours = [median_time(kernel_surface, s, sizes.repeats) for s in scenes]
        theirs = [median_time(torch_surface, s, sizes.repeats) for s in scenes]
        load = meter.cores()
        results = [(kernel_surface(s), torch_surface(s)) for s in scenes]
        gap = max(float((k.xy - t.xy).abs().max()) for k, t in results)
        same = statistics.mean(float(torch.equal(k.iterations, t.iterations)) for k, t in results)
        steps = statistics.mean(float(k.iterations.sum()) for k, _ in results)
        ratios = [t / o for t, o in zip(theirs, ours, strict=True)]
        rows.append(
            [
                str(n),
                f"{steps:.2f}",
                ms(quantile(theirs, 0.5)),
                ms(quantile(theirs, 0.9)),
                ms(quantile(ours, 0.5)),
                ms(quantile(ours, 0.9)),
                f"{statistics.median(ratios):.1f}",
                f"{1e6 * gap:.2f}",
                f"{same:.2f}",
                f"{load:.2f}",
            ]
        )
        print(f"  done: surface stage, {n} objects", flush=True)
    header = [
        "objects",
        "steps (mean)",
        "torch p50 ms",
        "torch p90 ms",
        "kernel p50 ms",
        "kernel p90 ms",
        "torch / kernel",
        "max |Δxy| µm",
        "same iterations",
        "other load (cores)",
    ]
    return table(header, rows)


def surface_throughput_section(sizes: Sizes) -> tuple[str, float]:
    """Table (d), throughput part; also returns the first call's seconds (new shapes)."""
    set_threads(2)
    pool = random_scenes(sizes.batch, SceneSpec(min_objects=4, max_objects=4), THROUGHPUT_SEED)
    pool = after_voxel_stage(pool)
    start = time.perf_counter()
    kernel_surface(pool)  # samples every shape (torch), once
    first = time.perf_counter() - start
    head = pool.select(slice(0, min(TORCH_SURFACE_BATCH, sizes.batch)))
    rows = []
    for threads in THREADS:
        set_threads(threads)
        kernel_surface(pool.select(slice(0, 2 * SURFACE_PARALLEL_MIN_SCENES)))  # both variants
        meter = OtherLoad()
        ours = sizes.batch / median_time(kernel_surface, pool, sizes.batch_repeats)
        theirs = head.num_scenes / median_time(torch_surface, head, 1)
        rows.append(
            [
                str(sizes.batch),
                str(threads),
                f"{theirs:.0f}",
                f"{ours:.0f}",
                f"{1e3 / ours:.3f}",
                f"{ours / theirs:.0f}",
                f"{meter.cores():.2f}",
            ]
        )
        print(f"  done: surface stage, batch {sizes.batch}, {threads} thread(s)", flush=True)
    header = [
        "batch",
        "threads",
        f"torch scenes/s (first {head.num_scenes})",
        "kernel scenes/s",
        "kernel ms/scene",
        "kernel / torch",
        "other load (cores)",
    ]
    return table(header, rows), first


def voxel_stage(scene: SceneBatch) -> RepulsionResult:
    """repulse's voxel stage with the default config: the compiled loop to 5 mm."""
    coarse = torch.full((scene.num_scenes,), DEFAULT.coarse_tolerance, dtype=scene.dtype)
    result = repulse_upright(scene, DEFAULT, DEFAULT.balance, coarse)
    if result is None:
        raise RuntimeError("the benchmark scenes are upright, the kernel must take them")
    return result


def full_section(sizes: Sizes) -> tuple[str, str, float, float, dict[int, float]]:
    """Table (e): the whole repulsion per scene and batched, and where one scene's time goes;
    also returns its p50 (seconds) with both stages compiled and with the torch surface stage,
    and scenes/s per thread count."""
    set_threads(1)
    batch = random_scenes(sizes.scenes, SceneSpec(min_objects=4, max_objects=4), seed_for(4))
    scenes = [one_scene(batch, b) for b in range(sizes.scenes)]
    with torch_surface_stage():
        torch_stage = [median_time(full_repulsion, s, sizes.repeats) for s in scenes]
    for s in scenes:
        full_repulsion(s)  # warm-up
    meter = OtherLoad()
    ours = [median_time(full_repulsion, s, sizes.repeats) for s in scenes]
    load = meter.cores()
    steps = statistics.mean(float(full_repulsion(s).iterations.sum()) for s in scenes)
    separated = statistics.mean(float(full_repulsion(s).converged.all()) for s in scenes)
    voxel = [median_time(voxel_stage, s, sizes.repeats) for s in scenes]
    handed = [after_voxel_stage(s) for s in scenes]
    surface = [median_time(kernel_surface, s, sizes.repeats) for s in handed]
    glue = [t - v - f for t, v, f in zip(ours, voxel, surface, strict=True)]
    parts = table(
        ["part of repulse (one 4-object scene, 1 thread)", "p50 ms", "p90 ms"],
        [
            [name, ms(quantile(values, 0.5)), ms(quantile(values, 0.9))]
            for name, values in (
                ("all (the first row of the table above)", ours),
                ("voxel stage alone: repulsion_kernel.repulse_upright", voxel),
                ("surface stage alone: refinement_kernel.separate_upright", surface),
                ("all − the two stages called alone (< 0: the fused call saves)", glue),
            )
        ],
    )
    rows = [
        [
            "one 4-object scene per call",
            "1",
            f"{steps:.2f}",
            f"{separated:.2f}",
            f"{ms(quantile(ours, 0.5))} / {ms(quantile(ours, 0.9))}",
            f"{1 / statistics.mean(ours):.0f}",
            f"{ms(quantile(torch_stage, 0.5))} / {ms(quantile(torch_stage, 0.9))}",
            f"{load:.2f}",
        ]
    ]
    pool = random_scenes(sizes.batch, SceneSpec(min_objects=4, max_objects=4), THROUGHPUT_SEED)
    rates: dict[int, float] = {}
    full_repulsion(pool)  # warm-up (the shapes are those of (d))
    for threads in THREADS:
        set_threads(threads)
        full_repulsion(pool.select(slice(0, 2 * SURFACE_PARALLEL_MIN_SCENES)))
        meter = OtherLoad()
        seconds = median_time(full_repulsion, pool, sizes.batch_repeats)
        result = full_repulsion(pool)
        rates[threads] = sizes.batch / seconds
        rows.append(
            [
                f"batch of {sizes.batch}",
                str(threads),
                f"{float(result.iterations.double().mean()):.2f}",
                f"{float(result.converged.double().mean()):.2f}",
                f"{1e3 * seconds / sizes.batch:.3f} per scene",
                f"{rates[threads]:.0f}",
                "",
                f"{meter.cores():.2f}",
            ]
        )
    print("  done: whole repulsion", flush=True)
    header = [
        "calls",
        "threads",
        "steps (mean, both stages)",
        "separated",
        "ms (p50 / p90)",
        "scenes/s",
        "with the torch surface stage: ms (p50 / p90)",
        "other load (cores)",
    ]
    return table(header, rows), parts, quantile(ours, 0.5), quantile(torch_stage, 0.5), rates


def print_surface_sections(sizes: Sizes) -> None:
    """Run and print (d) and (e)."""
    probe = after_voxel_stage(random_scenes(1, SceneSpec(4, 4), seed=1))
    torch_surface(probe)  # its shapes' samples
    loaded = median_time(kernel_surface, probe, 1)
    print(f"- surface kernel's first call (numba cache load or compile): {loaded:.2f} s")
    print(f"- surface settings: {surface_settings()}; tolerance {DEFAULT.tolerance} m; kernel "
          f"parallel over scenes from {SURFACE_PARALLEL_MIN_SCENES} scenes")  # fmt: skip
    print("Running the surface stage ...", flush=True)
    latency = surface_latency_section(sizes)
    throughput, first = surface_throughput_section(sizes)
    print("Running the whole repulsion ...", flush=True)
    full, parts, p50, torch_p50, rates = full_section(sizes)

    print("\n## (d) The surface stage after the voxel stage\n")
    print(latency)
    print(
        f"\n1 thread; {sizes.scenes} scenes per row, each timed {sizes.repeats}× (median kept), "
        f"after a warm-up (a shape's samples are made, compiled, the first time it is seen). "
        f"'steps': Gauss–Newton steps per scene. 'max |Δxy|': largest difference of the offsets "
        f"(float32 scenes: the torch path rounds every step to float32, the kernel runs in "
        f"float64).\n"
    )
    print(throughput)
    print(
        f"\nOne call per batch, median of {sizes.batch_repeats}. With OMP_WAIT_POLICY unset, "
        f"numba's OpenMP workers spin for seconds after a parallel call, and slow what runs "
        f"next (torch above all) when the cores are shared. The first call on the batch's "
        f"{4 * sizes.batch} new shapes took {first:.1f} s ({1e3 * first / (4 * sizes.batch):.1f} "
        f"ms per shape: sampling the shapes, sampling_kernel.shape_grid)."
    )
    print("\n## (e) The whole repulsion (default config), both stages compiled\n")
    print(full)
    print()
    print(parts)
    rate = rates.get(2, float("nan"))
    print()
    print(
        table(
            ["target", "measured", "target value", "measured / target", "met", "torch surface"],
            [
                [
                    "p50 latency, one 4-object scene, 1 thread",
                    f"{1e3 * p50:.2f} ms",
                    "≤ 2 ms",
                    f"{p50 / TARGET_LATENCY_S:.2f}×",
                    "yes" if p50 <= TARGET_LATENCY_S else "no",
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
    print(
        "\nWarm shapes (seen before): a service whose shapes are new each call pays the sampling "
        "of (d) on top."
    )


def voxel_sections(sizes: Sizes, cfg: RepulsionConfig) -> None:
    """Run and print (a), (b) and (c)."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer scenes, batch 256")
    parser.add_argument("--surface-only", action="store_true", help="only (d) and (e)")
    args = parser.parse_args()
    sizes = QUICK if args.quick else FULL
    cfg = VOXEL_STAGE
    started = time.perf_counter()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    print(f"# Repulsion kernel benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}; numba {numba.__version__}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    # libgomp's workers spin after a parallel region unless told otherwise (see (d)).
    print(f"- OMP_WAIT_POLICY: {os.environ.get('OMP_WAIT_POLICY', 'unset')}")
    print(f"- command: python bench/repulsion_kernel.py{' --quick' if args.quick else ''}")
    print(f"- config: {cfg}; kernel parallel over scenes from {PARALLEL_MIN_SCENES} scenes")
    if not args.surface_only:
        voxel_sections(sizes, cfg)
        print()
    print_surface_sections(sizes)
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
