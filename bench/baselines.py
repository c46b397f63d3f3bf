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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.spatial import ConvexHull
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
from sqpd.models.poses import quaternion_to_matrix, yaw_from_quaternion, yaw_matrix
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


# ---------------------------------------------------------------------------------------------
# The least total planar translation that separates a scene (a near-optimal reference)

#: Sides of the regular polygon that stands for a cylinder's footprint (circumscribed, so a
#: configuration separated for it is separated for the circle; its corners stick out by
#: r (1 / cos(π / 64) − 1) ≈ 0.0012 r).
CIRCLE_SIDES = 64

#: Boundary points of a superquadric's footprint (:func:`footprints`).
SUPERELLIPSE_POINTS = 256


def footprints(scene_one: SceneBatch, superquadric: bool = False) -> list[F64]:
    """Each real object's footprint in the table plane relative to its centre, (K, 2) vertices
    (metres, world axes), turned by its yaw: the true box's rectangle or the cylinder's
    circumscribed :data:`CIRCLE_SIDES`-gon; with ``superquadric``, the superquadric's widest
    cross-section instead, |x/a1|^(2/e2) + |y/a2|^(2/e2) ≤ 1 (boxes' corners rounded), as
    :data:`SUPERELLIPSE_POINTS` boundary points. Upright objects only (roll and pitch are
    ignored)."""
    slots = check_one(scene_one)
    yaws = yaw_from_quaternion(scene_one.quaternions[0, slots].detach().double())
    result = []
    for k, p, yaw in zip(slots, primitives(scene_one), yaws.tolist(), strict=True):
        if superquadric:
            e2 = float(scene_one.exponents[0, k, 1])
            angle = np.arange(SUPERELLIPSE_POINTS) * 2 * np.pi / SUPERELLIPSE_POINTS
            c, s = np.cos(angle), np.sin(angle)
            unit = np.stack((np.sign(c) * np.abs(c) ** e2, np.sign(s) * np.abs(s) ** e2), -1)
            local = unit * p.half[:2]
        elif p.kind == "cylinder":
            angle = (np.arange(CIRCLE_SIDES) + 0.5) * 2 * np.pi / CIRCLE_SIDES
            radius = p.half[0] / np.cos(np.pi / CIRCLE_SIDES)
            local = radius * np.stack((np.cos(angle), np.sin(angle)), -1)
        else:
            local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * p.half[:2]
        c, s = np.cos(yaw), np.sin(yaw)
        result.append(local @ np.array([[c, s], [-s, c]]))
    return result


def _pair_facets(a: F64, b: F64) -> F64:
    """(K, 3) facets (n_x, n_y, h) of D = B ⊕ (−A), the offsets c_i − c_j of two footprints'
    centres at which footprint i (vertices a) overlaps footprint j (b): x ∈ D ⇔ n · x ≤ h for
    every facet, and max_k (n_k · x − h_k) is the signed distance of x to D's boundary (its
    negative is the pair's penetration depth) for x inside."""
    hull = ConvexHull((b[None, :, :] - a[:, None, :]).reshape(-1, 2))
    equations: F64 = hull.equations  # n · x + offset ≤ 0 inside, n unit
    return np.concatenate((equations[:, :2], -equations[:, 2:]), -1)


@dataclass(frozen=True)
class MotionOptimum:
    """What :func:`minimum_planar_motion` returns.

    Attributes:
        translations: (n, 2) each real object's translation (slot order), metres.
        motion: Σ_i ‖t_i‖, metres.
        depth: the deepest footprint penetration left (≤ 0: apart), metres.
    """

    translations: F64
    motion: float
    depth: float


class _Problem:
    """min Σ_i ‖t_i‖ over (n, 2) translations subject to every pair of footprints being apart,
    with one separating facet chosen per pair (a linear constraint; the chosen facets make an
    inner approximation of the separated set, so every answer is separated)."""

    def __init__(self, centres: F64, shapes: list[F64], tolerance: float = 0.0) -> None:
        self.n = len(shapes)
        self.pairs = [(i, j) for i in range(self.n) for j in range(i + 1, self.n)]
        self.offset = np.array([centres[i] - centres[j] for i, j in self.pairs])
        self.facets = [_pair_facets(shapes[i], shapes[j]) for i, j in self.pairs]
        for f in self.facets:
            f[:, 2] -= tolerance  # a pair may stay ``tolerance`` deep

    def slack(self, t: F64) -> list[F64]:
        """Per pair, (K,) n_k · x − h_k at translations t (n, 2): separated where max ≥ 0."""
        return [
            f[:, :2] @ (self.offset[p] + t[i] - t[j]) - f[:, 2]
            for p, ((i, j), f) in enumerate(zip(self.pairs, self.facets, strict=True))
        ]

    def violation(self, t: F64) -> float:
        """How far the deepest pair is past the tolerance, metres (≤ 0: within it)."""
        return -min((float(s.max()) for s in self.slack(t)), default=0.0)

    def solve(self, axes: list[int], start: F64) -> F64:
        """The least Σ‖t_i‖ with pair p held apart by its facet ``axes[p]``, from ``start``."""
        rows = np.zeros((len(self.pairs), 2 * self.n))
        bound = np.zeros(len(self.pairs))
        for p, ((i, j), f) in enumerate(zip(self.pairs, self.facets, strict=True)):
            normal, h = f[axes[p], :2], f[axes[p], 2]
            rows[p, 2 * i : 2 * i + 2], rows[p, 2 * j : 2 * j + 2] = normal, -normal
            bound[p] = h - normal @ self.offset[p]
        smooth = 1e-14  # m²: Σ √(‖t‖² + smooth) is differentiable at t = 0

        def objective(flat: F64) -> tuple[float, F64]:
            t = flat.reshape(-1, 2)
            norm = np.sqrt((t * t).sum(-1) + smooth)
            gradient: F64 = (t / norm[:, None]).reshape(-1)
            return float(norm.sum()), gradient

        result = minimize(
            objective, start.reshape(-1), jac=True, method="SLSQP",
            constraints=[{"type": "ineq", "fun": lambda x: rows @ x - bound,
                          "jac": lambda x: rows}],
            options={"maxiter": 500, "ftol": 1e-14},
        )  # fmt: skip
        solved: F64 = result.x.reshape(-1, 2)
        # Guard against a solver stopping short: keep the answer only if it is separated.
        return solved if self.violation(solved) <= 1e-9 else start

    @staticmethod
    def motion(t: F64) -> float:
        return float(np.linalg.norm(t, axis=-1).sum())

    def descend(self, start: F64) -> F64:
        """Facets re-chosen (the most separating one per pair) until they no longer change: each
        solve starts from a point feasible for the new facets, so Σ‖t_i‖ never grows."""
        t = start
        axes = [int(s.argmax()) for s in self.slack(t)]
        for _ in range(50):
            t = self.solve(axes, t)
            new = [int(s.argmax()) for s in self.slack(t)]
            if new == axes:
                break
            axes = new
        return t

    def improve(self, t: F64, alternatives: int) -> F64:
        """Local search: for each pair held tight, try its ``alternatives`` next-best facets
        (each re-descended); keep any that lowers Σ‖t_i‖, until none does."""
        best = self.motion(t)
        improved = True
        while improved:
            improved = False
            slack = self.slack(t)
            axes = [int(s.argmax()) for s in slack]
            for p, s in enumerate(slack):
                if s.max() > 1e-7:
                    continue  # not tight: another facet cannot lower the motion locally
                for k in np.argsort(-s)[1 : 1 + alternatives]:
                    trial_axes = list(axes)
                    trial_axes[p] = int(k)
                    trial = self.descend(self.solve(trial_axes, t))
                    if self.violation(trial) <= 1e-9 and self.motion(trial) < best - 1e-9:
                        t, best, improved = trial, self.motion(trial), True
                        break
                if improved:
                    break
        return t


def minimum_planar_motion(
    scene_one: SceneBatch,
    starts: Sequence[F64] = (),
    alternatives: int = 4,
    superquadric: bool = False,
    tolerance: float = 0.0,
) -> MotionOptimum:
    """A near-optimal min Σ_i ‖t_i‖ over planar translations t_i (yaw kept) that separate the
    objects' footprints (true boxes and cylinders, the geometry of
    :func:`matching_separation_bound`), by local search over which facet of each pair's
    Minkowski difference holds the pair apart (a convex problem, SLSQP, for each choice).

    Args:
        scene_one: one scene (B = 1) of upright boxes and cylinders.
        starts: (n, 2) translations to start from besides zero (e.g. another method's answer).
        alternatives: facets tried per tight pair in the local search.
        superquadric: separate the superquadrics' footprints (:func:`footprints`) instead of
            the true boxes and cylinders.
        tolerance: the footprint penetration depth a pair may keep, metres.

    Returns:
        The best translations over the starts: an upper bound on the true optimum (every
        answer is separated), and a lower bound for no method.
    """
    slots = check_one(scene_one)
    centres = scene_one.positions[0, slots, :2].detach().double().numpy()
    problem = _Problem(centres, footprints(scene_one, superquadric), tolerance)
    best: F64 | None = None
    for start in (np.zeros((problem.n, 2)), *starts):
        t = problem.improve(problem.descend(np.asarray(start, dtype=np.float64)), alternatives)
        if best is None or problem.motion(t) < problem.motion(best):
            best = t
    assert best is not None
    return MotionOptimum(best, problem.motion(best), problem.violation(best) + tolerance)
