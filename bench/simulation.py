"""Benchmark of dataset generation: scenes per second at 1 and 2 workers and the cost split.

Run: ``python bench/simulation.py [--scenes 80] [--shard-size 10]``. Scenes are split over 1..4
objects as in the real dataset; the estimate for the full 12000/1200/1200 dataset scales the
best measured rate.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sqpd.client.sim.episode import CostSplit
from sqpd.client.sim.generate import GenerateConfig, generate

FULL = 12000 + 1200 + 1200


def measure(scenes: int, workers: int, shard_size: int) -> tuple[float, CostSplit]:
    """Wall time (s) and worker cost split of generating ``scenes`` training scenes."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = GenerateConfig(
            out=Path(tmp),
            seed=0,
            train=scenes,
            val=0,
            test=0,
            shard_size=shard_size,
            workers=workers,
            progress=False,
        )
        t = time.perf_counter()
        _, cost = generate(cfg)
        return time.perf_counter() - t, cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenes", type=int, default=80)
    parser.add_argument("--shard-size", type=int, default=10)
    args = parser.parse_args()
    rows = []
    for workers in (1, 2):
        wall, cost = measure(args.scenes, workers, args.shard_size)
        rows.append((workers, wall, cost))
    print(
        f"{args.scenes} scenes (1..4 objects), shards of {args.shard_size}, camera 640x480 ray cast"
    )
    print(
        f"{'workers':>7} {'wall s':>7} {'scenes/s':>9} {'physics':>8} {'camera':>8} "
        f"{'writing':>8} {'other':>7}"
    )
    for workers, wall, cost in rows:
        busy = cost.physics + cost.camera + cost.writing
        other = max(0.0, wall * workers - busy)
        split = [
            100 * v / (wall * workers) for v in (cost.physics, cost.camera, cost.writing, other)
        ]
        print(
            f"{workers:>7} {wall:>7.2f} {args.scenes / wall:>9.2f} "
            + " ".join(f"{v:>7.1f}%" for v in split[:3])
            + f" {split[3]:>6.1f}%"
        )
    best = max(args.scenes / wall for _, wall, _ in rows)
    print(f"full dataset ({FULL} scenes) at {best:.1f} scenes/s: about {FULL / best / 60:.0f} min")
    print("cost shares are of worker time (wall x workers); 'other' = start-up, scene set-up, idle")


if __name__ == "__main__":
    main()
