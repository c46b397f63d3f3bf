"""Baselines for the repulsion benchmark, and exact (non-voxel) checks of its results.

* :func:`algorithm1_loop`: a direct, readable transcription of thesis Algorithm 1 for one
  scene: Python loops over objects i and j, vectorised over the voxels of i, with the same
  distance, step weight ε, balance β, per-step caps and stop rule as
  :func:`sqpd.models.repulsion.repulse`, so that the two give the same poses.
* :func:`mujoco_depenetrate`: what a user might do instead: load the poses into MuJoCo on a
  table and step until no two objects penetrate deeper than 0.5 mm.
* :func:`minimum_separating_translation`, :func:`matching_separation_bound`,
  :func:`fcl_max_penetration`: exact pairwise penetration depths from python-fcl (Box and
  Cylinder primitives, not voxels; the fcl helpers live in
  :mod:`sqpd.models.evaluation.baselines`), to judge how far each method moves the objects and
  how much penetration it leaves.

Every function takes one scene as a :class:`~sqpd.models.scene.SceneBatch` with B = 1 (world
frame, metres, quaternions x, y, z, w); padded slots (mask False) are ignored. Objects must be
upright boxes (e = (0.2, 0.2), a = half extents) or cylinders (e = (0.2, 1.0),
a = (r, r, h/2)) as built by :mod:`sqpd.models.scene_builder`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.evaluation.baselines import (
    CYLINDER_E2_THRESHOLD,
    MujocoResult,
    Primitive,
    check_one,
    fcl_max_penetration,
    mujoco_depenetrate,
    pair_penetration_depths,
    primitives,
    scene_mjcf,
)
from sqpd.models.geometry import normalized_distance, radial_distance, voxelize
from sqpd.models.poses import quaternion_to_matrix, yaw_matrix
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch

F64 = NDArray[np.float64]

__all__ = ["CYLINDER_E2_THRESHOLD", "MujocoResult", "Primitive", "fcl_max_penetration",
           "mujoco_depenetrate", "pair_penetration_depths", "primitives", "scene_mjcf"]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Algorithm 1, transcribed


@dataclass(frozen=True)
class LoopResult:
    """What :func:`algorithm1_loop` returns; N is the scene's slot count.

    Attributes:
        positions: (N, 3) adjusted positions, metres, world frame.
        quaternions: (N, 4) adjusted orientations (x, y, z, w), world frame.
        displacement: (N, 3) each object's (Δx, Δy, Δyaw), metres and radians; 0 for padding.
        iterations: gradient steps taken.
        converged: whether the deepest penetration reached ``config.tolerance``.
        max_depth: deepest voxel penetration δ_p,max at the final poses, metres.
    """

    positions: Tensor
    quaternions: Tensor
    displacement: Tensor
    iterations: int
    converged: bool
    max_depth: float


def _clip(step: Tensor, limit: float | None) -> Tensor:
    """Scale ``step`` down to norm ``limit`` if it is longer (same rule as ``repulse``)."""
    if limit is None:
        return step
    norm = float(step.norm())
    return step * (limit / norm) if norm > limit else step


def algorithm1_loop(scene_one: SceneBatch, config: RepulsionConfig | None = None) -> LoopResult:
    """Thesis Algorithm 1 for one scene, written as loops over objects.

    The voxels of every object are built once (object-centric, ``config.voxel_size``). Each
    iteration evaluates ``V = Σ_i Σ_{j≠i} Σ_k δ_p(T_j⁻¹ T_i x_ik, s_j) d³`` and
    ``δ_p,max`` with a Python ``for i`` / ``for j`` loop over objects; the sum over the voxels
    k of i is one tensor expression over all of them (no culling). If ``δ_p,max`` exceeds the
    tolerance, ∇V with respect to every object's (t_xy, θ_z) comes from autograd and each
    object moves by ``−(1 + β) ε ∇_t V`` and turns by ``−(1 − β) ε ∇_θ V``, each step capped at
    ``max_translation_step`` (metres, Euclidean norm) and ``max_rotation_step`` (radians),
    until ``δ_p,max ≤ tolerance`` or ``max_iterations`` steps. Yaw turns an object about the
    world z-axis through its centre.

    Args:
        scene_one: one scene (B = 1).
        config: the settings (``RepulsionConfig()`` when None); ``balance`` is β.

    Returns:
        The adjusted poses, displacements, iteration count and convergence.
    """
    cfg = config or RepulsionConfig()
    slots = check_one(scene_one)
    measure = normalized_distance if cfg.distance == "normalized" else radial_distance
    beta = min(max(cfg.balance, -0.999), 0.999)
    d = cfg.voxel_size
    sizes = [scene_one.sizes[0, k] for k in slots]
    exponents = [scene_one.exponents[0, k] for k in slots]
    base_position = [scene_one.positions[0, k] for k in slots]
    base_rotation = [quaternion_to_matrix(scene_one.quaternions[0, k]) for k in slots]
    voxels = [voxelize(sizes[i], exponents[i], d) for i in range(len(slots))]
    count = len(slots)
    dtype = scene_one.dtype
    xy = [torch.zeros(2, dtype=dtype) for _ in range(count)]
    yaw = [torch.zeros((), dtype=dtype) for _ in range(count)]

    iterations = 0
    converged = False
    depth_max = 0.0
    for step in range(cfg.max_iterations + 1):
        t_xy = [v.clone().requires_grad_() for v in xy]
        theta = [v.clone().requires_grad_() for v in yaw]
        rotation = [yaw_matrix(theta[i]) @ base_rotation[i] for i in range(count)]
        position = [
            base_position[i] + torch.nn.functional.pad(t_xy[i], (0, 1)) for i in range(count)
        ]
        potential = torch.zeros((), dtype=dtype)
        depth_max = 0.0
        for i in range(count):
            world = voxels[i] @ rotation[i].T + position[i]  # (K_i, 3) voxels of i, world
            for j in range(count):
                if j == i:
                    continue
                local = (world - position[j]) @ rotation[j]  # T_j⁻¹ T_i x_ik
                delta_p = torch.relu(-measure(local, sizes[j], exponents[j]))
                potential = potential + delta_p.sum() * d**3
                depth_max = max(depth_max, float(delta_p.detach().max()))
        if depth_max <= cfg.tolerance:
            converged = True
            break
        if step == cfg.max_iterations:
            break
        grads = torch.autograd.grad(potential, [*t_xy, *theta], allow_unused=True)
        for i in range(count):
            g_xy, g_theta = grads[i], grads[count + i]
            if g_xy is not None:
                xy[i] = xy[i] - _clip((1 + beta) * cfg.step_weight * g_xy, cfg.max_translation_step)
            if g_theta is not None:
                turn = _clip((1 - beta) * cfg.step_weight * g_theta[None], cfg.max_rotation_step)
                yaw[i] = yaw[i] - turn[0]
        iterations += 1

    positions = scene_one.positions[0].clone()
    quaternions = scene_one.quaternions[0].clone()
    displacement = positions.new_zeros((positions.shape[0], 3))
    for i, k in enumerate(slots):
        displacement[k, :2], displacement[k, 2] = xy[i], yaw[i]
        if bool((displacement[k] != 0).any()):
            positions[k, :2] = positions[k, :2] + xy[i]
            quaternions[k] = _turn_quaternion(float(yaw[i]), quaternions[k])
    return LoopResult(positions, quaternions, displacement, iterations, converged, depth_max)


def _turn_quaternion(yaw: float, q: Tensor) -> Tensor:
    """q_z(yaw) ⊗ q for a quaternion q (4,) (x, y, z, w): q turned about world z by yaw rad."""
    c, s = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    x, y, z, w = q.unbind(-1)
    return torch.stack((c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z))


# ---------------------------------------------------------------------------------------------
# Separation bounds from exact penetration (python-fcl)


def minimum_separating_translation(scene_one: SceneBatch) -> float:
    """Σ over penetrating pairs of the pair's exact penetration depth, metres.

    Each pair needs a relative translation of at least its depth, so this is the lower bound
    on total translation the issue asks for. It is exact for a single pair; with several pairs
    sharing an object it can exceed the true minimum (one object moved once can clear two
    pairs) — :func:`matching_separation_bound` is the strict bound. It bounds pure
    translations only: a yaw turn about the centre can also separate objects.
    """
    return float(sum(pair_penetration_depths(scene_one).values()))


def matching_separation_bound(scene_one: SceneBatch) -> float:
    """A strict lower bound (metres) on Σ_i ‖t_i‖ over translations t_i that separate a scene.

    For a pair (i, j) of depth p_ij, ‖t_i‖ + ‖t_j‖ ≥ ‖t_i − t_j‖ ≥ p_ij. Summing this over
    disjoint pairs counts each object at most once, so the maximum-weight matching of the
    penetration graph (exact, by dynamic programming over subsets) is a lower bound.
    """
    depths = pair_penetration_depths(scene_one)
    count = len(primitives(scene_one))
    best: dict[int, float] = {}

    def solve(free: int) -> float:
        if free in best:
            return best[free]
        if free == 0:
            return 0.0
        i = (free & -free).bit_length() - 1  # lowest free object: unmatched, or matched to j
        rest = free & ~(1 << i)
        value = solve(rest)
        for j in range(i + 1, count):
            if rest >> j & 1 and (i, j) in depths:
                value = max(value, depths[(i, j)] + solve(rest & ~(1 << j)))
        best[free] = value
        return value

    return solve((1 << count) - 1)


def planar_translation(before: Tensor, after: Tensor, mask: Tensor) -> float:
    """Σ over real objects of the xy distance each centre moved, metres.

    Args:
        before, after: (N, 3) positions, metres, world frame. mask: (N,) bool real objects.
    """
    return float(((after - before)[:, :2].norm(dim=-1) * mask).sum())
