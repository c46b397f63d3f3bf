"""How far repulsion moves objects against the python-fcl matching bound and a near-optimal
reference, per setting.

Run: ``python bench/repulsion_motion.py [--scenes 10] [--counts 2 3 4 8]``. On the
seeded penetrating scenes of ``bench/repulsion.py`` (its ``seed_for``) it prints, per object
count and setting, the mean total planar motion Σ‖Δxy‖ over the mean fcl matching bound (the
issue's ratio, target ≤ 1.3), over the mean near-optimal translation-only motion that separates
the superquadrics to 1 mm (the meaningful ratio: what a method could reach without turning
objects), the deepest penetration left between the superquadrics (1 mm voxels) and the fraction
within 1 mm.

The references (:func:`bench.baselines.minimum_planar_motion`, translations only, yaw kept;
local search from zero and from the answers of ours): "optimum, true shapes" separates the true
boxes and cylinders (the geometry of the bound) completely; "optimum, superquadrics, 1 mm"
separates the superquadrics' widest cross-sections to 1 mm, the task ours solves. Their rows'
depth column is measured like any other row's.

Rows: the defaults; the voxel stage alone (the thesis rule at 5 mm); the surface stage taking
over at a larger voxel depth (``coarse_tolerance`` 10 mm, 20 mm, and 1 m, i.e. the surface stage
alone); and the defaults followed by a common pull-back: every object's offset scaled by the
smallest of 0.7, 0.8, 0.85, 0.9, 0.95 that leaves no 1 mm voxel deeper than 1 mm (a scene keeps
its offsets where none does).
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

from bench.baselines import minimum_planar_motion, planar_translation
from bench.repulsion import (
    TARGET_DEPTH,
    bounds,
    one_scene,
    seed_for,
    superquadric_depth,
    table,
)
from sqpd.models.poses import yaw_quaternion_product
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.threads import set_torch_threads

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


def optimum(superquadric: bool) -> Method:
    """The near-optimal translations (:func:`minimum_planar_motion`), started from zero and
    from the answer of ours."""
    tolerance = TARGET_DEPTH if superquadric else 0.0

    def run(scene: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        real = scene.mask[0]
        starts = [
            (repulse(scene, cfg).positions[0, real, :2] - scene.positions[0, real, :2])
            .double()
            .numpy()
            for cfg in (RepulsionConfig(),)
        ]
        best = minimum_planar_motion(scene, starts, superquadric=superquadric,
                                     tolerance=tolerance)  # fmt: skip
        positions = scene.positions.clone()
        positions[0, real, :2] += torch.as_tensor(best.translations, dtype=positions.dtype)
        return positions, scene.quaternions

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=10, help="scenes per object count")
    parser.add_argument("--counts", type=int, nargs="+", default=[2, 3, 4, 8],
                        help="object counts")  # fmt: skip
    args = parser.parse_args()
    set_torch_threads(1)
    methods: dict[str, Method] = {
        "optimum, true shapes (translations only)": optimum(superquadric=False),
        "optimum, superquadrics, 1 mm (translations only)": optimum(superquadric=True),
        "defaults": settings(RepulsionConfig()),
        "voxel stage alone (thesis rule, 5 mm)": settings(
            RepulsionConfig(stopping="voxel", tolerance=0.005)
        ),
        "surface stage from 10 mm": settings(RepulsionConfig(coarse_tolerance=0.01)),
        "surface stage from 20 mm": settings(RepulsionConfig(coarse_tolerance=0.02)),
        "surface stage alone": settings(RepulsionConfig(coarse_tolerance=1.0)),
        "defaults, then a common pull-back": pulled_back,
    }
    reference = "optimum, superquadrics, 1 mm (translations only)"
    rows = []
    for n in args.counts:
        batch = random_scenes(args.scenes, SceneSpec(min_objects=n, max_objects=n), seed_for(n))
        scenes = [one_scene(batch, b) for b in range(args.scenes)]
        bound = float(np.mean(bounds(scenes).matching))
        outcomes: dict[str, tuple[float, list[float]]] = {}
        for name, method in methods.items():
            motion, depth = [], []
            for s in scenes:
                positions, quaternions = method(s)
                motion.append(planar_translation(s.positions[0], positions[0], s.mask[0]))
                depth.append(superquadric_depth(s.with_poses(positions, quaternions)))
            outcomes[name] = (float(np.mean(motion)), depth)
            print(f"  done: {n} objects, {name}", flush=True)
        best = outcomes[reference][0]
        for name, (motion_mean, depth) in outcomes.items():
            separated = float(np.mean([d <= TARGET_DEPTH for d in depth]))
            rows.append([str(n), name, f"{motion_mean / bound:.3f}", f"{motion_mean / best:.3f}",
                         f"{1e3 * max(depth):.2f}", f"{separated:.2f}"])  # fmt: skip
    print(f"\n{args.scenes} scenes per object count (bench/repulsion.py's seeds)\n")
    header = ["objects", "setting", "Σ‖Δxy‖ / fcl matching bound (issue)",
              "Σ‖Δxy‖ / SQ optimum (1 mm, translations)", "SQ depth left max mm",
              "within 1 mm"]  # fmt: skip
    print(table(header, rows))


if __name__ == "__main__":
    main()
