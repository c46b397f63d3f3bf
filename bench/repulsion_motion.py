"""How far repulsion moves objects against the python-fcl matching bound, per setting.

Run: ``python bench/repulsion_motion.py [--scenes 10]``. On the seeded penetrating scenes of
``bench/repulsion.py`` (its ``seed_for``; 4 and 8 objects) it prints, per setting, the mean
total planar motion Σ‖Δxy‖ over the mean fcl matching bound (the issue's target: ≤ 1.3), the
deepest penetration left between the superquadrics (1 mm voxels) and the fraction separated.

Rows: the defaults; the voxel stage alone (the thesis rule at 5 mm); the surface stage taking
over at a larger voxel depth (``coarse_tolerance`` 10 mm, 20 mm, and 1 m, i.e. the surface stage
alone); and the defaults followed by a common pull-back: every object's offset scaled by the
smallest of 0.7, 0.8, 0.85, 0.9, 0.95 that leaves no 1 mm voxel deeper than 1 mm (a scene
keeps its offsets where none does). Motion only, no timing: any machine gives the same table.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.baselines import planar_translation
from bench.repulsion import TARGET_DEPTH, bounds, one_scene, seed_for, superquadric_depth, table
from sqpd.models.poses import yaw_quaternion_product
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

PULL_BACK = (0.7, 0.8, 0.85, 0.9, 0.95)

Method = Callable[[SceneBatch], tuple[torch.Tensor, torch.Tensor]]


def settings(config: RepulsionConfig) -> Method:
    def run(scene: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        result = repulse(scene, config)
        return result.positions, result.quaternions

    return run


def pulled_back(scene: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """The defaults' answer with every offset scaled by the smallest factor of PULL_BACK that
    keeps the scene within TARGET_DEPTH (1 mm voxels)."""
    result = repulse(scene, RepulsionConfig())
    shift = torch.nn.functional.pad(result.displacement[..., :2], (0, 1))
    for factor in PULL_BACK:
        positions = scene.positions + factor * shift
        quaternions = yaw_quaternion_product(
            factor * result.displacement[..., 2], scene.quaternions
        )
        if superquadric_depth(scene.with_poses(positions, quaternions)) <= TARGET_DEPTH:
            return positions, quaternions
    return result.positions, result.quaternions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=10, help="scenes per object count")
    args = parser.parse_args()
    torch.set_num_threads(1)
    methods: dict[str, Method] = {
        "defaults": settings(RepulsionConfig()),
        "voxel stage alone (thesis rule, 5 mm)": settings(
            RepulsionConfig(stopping="voxel", tolerance=0.005)
        ),
        "surface stage from 10 mm": settings(RepulsionConfig(coarse_tolerance=0.01)),
        "surface stage from 20 mm": settings(RepulsionConfig(coarse_tolerance=0.02)),
        "surface stage alone": settings(RepulsionConfig(coarse_tolerance=1.0)),
        "defaults, then a common pull-back": pulled_back,
    }
    rows = []
    for n in (4, 8):
        batch = random_scenes(args.scenes, SceneSpec(min_objects=n, max_objects=n), seed_for(n))
        scenes = [one_scene(batch, b) for b in range(args.scenes)]
        bound = float(np.mean(bounds(scenes).matching))
        for name, method in methods.items():
            motion, depth = [], []
            for s in scenes:
                positions, quaternions = method(s)
                motion.append(planar_translation(s.positions[0], positions[0], s.mask[0]))
                depth.append(superquadric_depth(s.with_poses(positions, quaternions)))
            separated = float(np.mean([d <= TARGET_DEPTH for d in depth]))
            rows.append([str(n), name, f"{float(np.mean(motion)) / bound:.3f}",
                         f"{1e3 * max(depth):.2f}", f"{separated:.2f}"])  # fmt: skip
            print(f"  done: {n} objects, {name}", flush=True)
    print(f"\n{args.scenes} scenes per object count (bench/repulsion.py's seeds)\n")
    header = ["objects", "setting", "Σ‖Δxy‖ / fcl matching bound", "SQ depth left max mm",
              "within 1 mm"]  # fmt: skip
    print(table(header, rows))


if __name__ == "__main__":
    main()
