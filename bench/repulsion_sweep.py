"""The sweep behind the repulsion defaults: voxel size, step weight ε and the per-step cap.

For each setting it repulses the same seeded penetrating scenes (the shared scene builder) and
prints convergence, iterations, time per scene, how far objects were moved, and the deepest
penetration left measured independently on 2 mm voxels. Run: ``python bench/repulsion_sweep.py``
(``--quick`` for fewer scenes).
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch

from sqpd.models.penetration import measure_penetration
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.threads import set_torch_threads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    set_torch_threads(args.threads)
    count = 30 if args.quick else 100
    print(f"{time.strftime('%Y-%m-%d %H:%M')}, {count} scenes per object count, "
          f"{args.threads} thread(s), torch {torch.__version__}")  # fmt: skip
    print(
        "| objects | voxel mm | ε | cap mm | converged | iterations mean/max | ms/scene "
        "| Σ‖Δxy‖ mm | deepest left (2 mm voxels) p99 mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for objects in (4, 8):
        scenes = random_scenes(count, SceneSpec(min_objects=objects, max_objects=objects), 1)
        grid = itertools.product((0.005, 0.01), (50.0, 200.0, 500.0), (0.003, 0.005, 0.01, None))
        for voxel, eps, cap in grid:
            config = RepulsionConfig(voxel_size=voxel, step_weight=eps, max_translation_step=cap)
            start = time.perf_counter()
            result = repulse(scenes, config)
            ms = 1e3 * (time.perf_counter() - start) / count
            after = scenes.with_poses(result.positions, result.quaternions)
            left = measure_penetration(after, 0.002).scene_max_depth()
            moved = result.displacement[..., :2].norm(dim=-1).sum(-1).mean()
            cap_text = "none" if cap is None else f"{1e3 * cap:.0f}"
            print(f"| {objects} | {1e3 * voxel:.0f} | {eps:.0f} | {cap_text} | "
                  f"{result.converged.double().mean():.2f} | "
                  f"{result.iterations.double().mean():.1f}/{int(result.iterations.max())} | "
                  f"{ms:.1f} | {1e3 * moved:.1f} | {1e3 * left.quantile(0.99):.1f} |",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
