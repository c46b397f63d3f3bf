"""A short, load-robust timing of the repulsion, to compare two versions of the code run one
after the other (A/B/A/B, each from its own checkout with its own PYTHONPATH).

Run: ``NUMBA_NUM_THREADS=2 python bench/repulsion_ab.py``. Prints one line:

1. new scene: the first :func:`~sqpd.models.repulsion.repulse` call on each of the 30
   4-object latency scenes of ``bench/repulsion.py`` (seed 1004), whose shapes are new (their
   surface samples are made in the call); 1 torch thread, p50 over the scenes;
2. seen scene: the median of 5 further calls per scene, p50 over the scenes;
3. batched: batches of 64 and 256 of the throughput pool (seed 2024, shapes seen before), 2
   threads, median of 3 calls: scenes/s on the wall clock and "CPU-based" (2 cores / the
   process's CPU seconds per scene, which includes numba's workers spinning between calls).

Wall times are also given as CPU times (``time.thread_time``): on a shared machine those
follow the code more than the load does.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from functools import partial

import torch

from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene_builder import SceneSpec, random_scenes


def clock(work: Callable[[], object]) -> tuple[float, float]:
    """Wall and thread CPU seconds of one call."""
    wall, cpu = time.perf_counter(), time.thread_time()
    work()
    return time.perf_counter() - wall, time.thread_time() - cpu


def main() -> None:
    torch.set_num_threads(1)
    cfg = RepulsionConfig()
    spec = SceneSpec(min_objects=4, max_objects=4)
    repulse(random_scenes(2, spec, 7), cfg)  # compile / load the kernels
    batch = random_scenes(30, spec, 1004)
    scenes = [batch.select(slice(b, b + 1)) for b in range(30)]
    first = [clock(partial(repulse, s, cfg)) for s in scenes]
    seen = []
    for s in scenes:
        runs = [clock(partial(repulse, s, cfg)) for _ in range(5)]
        seen.append((statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)))
    med = statistics.median
    line = (
        f"new scene p50 {1e3 * med(f[0] for f in first):.2f} ms wall / "
        f"{1e3 * med(f[1] for f in first):.2f} ms cpu; seen scene p50 "
        f"{1e3 * med(f[0] for f in seen):.2f} wall / {1e3 * med(f[1] for f in seen):.2f} cpu"
    )
    torch.set_num_threads(2)
    pool = random_scenes(256, spec, seed=2024)
    repulse(pool, cfg)  # its shapes seen, as in bench/repulsion.py's 2-thread rows
    for size in (64, 256):
        wall, cpu = [], []
        for _ in range(3):
            sub = pool.select(slice(0, size))
            start, process = time.perf_counter(), time.process_time()
            repulse(sub, cfg)
            wall.append(size / (time.perf_counter() - start))
            cpu.append(2 * size / (time.process_time() - process))
        line += f"; batch {size}: {med(wall):.0f}/s wall, {med(cpu):.0f}/s cpu-based"
    print(f"{line}; load average {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
