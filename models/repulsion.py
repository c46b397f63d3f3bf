"""The repulsion module (thesis §3.2, Algorithm 1): push penetrating objects apart.

Each object's planar pose (x, y, yaw) descends the penetration potential V of eq. 3.1.2:
``t_xy ← t_xy − (1 + β) ε ∇_t V`` and ``θ ← θ − (1 − β) ε ∇_θ V``, until the deepest voxel
penetration is at most a tolerance or ``max_iterations`` steps have been taken. Yaw turns an
object about the world z-axis through its own centre; height and tilt are kept.

The thesis stops there (``stopping="voxel"``, 5 mm). A voxel centre sees an overlap only where
one lies inside the other object, so that rule leaves real overlap (up to ~1 cm between the
superquadrics at 5 mm voxels). By default (``stopping="surface"``) the voxel loop runs to
``coarse_tolerance`` and :func:`sqpd.models.refinement.separate` then moves the objects on their
surface samples until none lies deeper than ``tolerance`` (1 mm) inside another.

Work per iteration is limited to what can change the answer: scenes that have converged drop
out, pairs whose bounding spheres are apart are skipped, and only voxels found inside another
object are evaluated with gradients (a voxel outside contributes exactly zero to V and ∇V).
Objects that penetrate nothing get a zero gradient, so they stay exactly where they were.

The loop is differentiable with respect to β (``differentiable=True`` keeps the graph of every
step, with second derivatives of V), so β can be learned against the pose loss (§3.3).
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from torch import Tensor, nn

from sqpd.models.columns import (
    ColumnObjects,
    candidate_points,
    column_candidates,
    planar_gradient,
    upright_objects,
    voxel_depth_gradient,
    voxel_depths,
)
from sqpd.models.configs import RepulsionConfig, Stopping
from sqpd.models.deadline import Deadline, check, flag_of
from sqpd.models.penetration import FlatObjects, PairEntries, entry_depths, inside_entries
from sqpd.models.poses import yaw_matrix
from sqpd.models.refinement import separate
from sqpd.models.refinement_kernel import separate_upright
from sqpd.models.repulsion_kernel import repulse_upright
from sqpd.models.repulsion_loop import (
    RepulsionResult,
    _displaced,
    _LoopState,
    _result,
)
from sqpd.models.scene import SceneBatch
from sqpd.models.upright_kernel import repulse_upright_surface


def repulse(
    scene: SceneBatch,
    config: RepulsionConfig | None = None,
    balance: Tensor | None = None,
    differentiable: bool = False,
    tolerance: Tensor | None = None,
    deadline: Deadline | None = None,
) -> RepulsionResult:
    """Adjust the planar poses of every scene's objects until they no longer penetrate.

    Args:
        scene: B scenes of up to N objects, world frame (metres; quaternions x, y, z, w).
        config: settings; ``RepulsionConfig()`` when None.
        balance: β as a 0-dim tensor (for instance a trainable parameter); ``config.balance``
            when None. It is clamped to [−0.999, 0.999].
        differentiable: keep the graph of every step so that the result is differentiable in
            ``balance`` (and in the input poses). Costs second derivatives; for training. Runs
            the voxel loop only (to ``coarse_tolerance`` when ``stopping="surface"``).
            Otherwise ∇V comes in closed form from voxels culled column by column, with the
            same result up to float rounding: compiled when every object is upright or tilted
            by less than ``config.upright_snap`` allows (both stages in one call,
            :mod:`sqpd.models.upright_kernel`; the snap moves a surface by ≤ 0.1 mm by
            default), else in torch
            (:mod:`sqpd.models.columns`, :mod:`sqpd.models.refinement`).
        tolerance: (B,) each scene's tolerance, metres, instead of ``config.tolerance``.
        deadline: the callers' deadline (:mod:`sqpd.models.deadline`; not with
            ``differentiable``): checked before every iteration, so the loops stop soon after
            it.

    Returns:
        The adjusted poses, per-object displacements, iterations, convergence flags and the
        deepest penetration before and after.

    Raises:
        Cancelled: the deadline passed (or its flag was set) before the work was done.
    """
    cfg = config or RepulsionConfig()
    dtype = scene.dtype
    if balance is None:  # RepulsionConfig checked it
        beta = _config_balance(cfg.balance, dtype)
    else:
        beta = torch.as_tensor(balance, dtype=dtype)
        if beta.ndim != 0 or not bool(torch.isfinite(beta)):
            raise ValueError(f"balance must be a finite scalar, got {beta}")
        beta = beta.clamp(-0.999, 0.999)
    b = scene.num_scenes
    if tolerance is None:  # RepulsionConfig checked it; full() rounds as clamp_min would
        wanted = torch.full((b,), cfg.tolerance, dtype=dtype)
        handover = (
            cfg.tolerance if cfg.stopping == "voxel" else max(cfg.tolerance, cfg.coarse_tolerance)
        )
        coarse = torch.full((b,), handover, dtype=dtype)
    else:
        if tolerance.shape != (b,) or not bool((tolerance >= 0).all()):
            raise ValueError(f"tolerance must be ({b},) non-negative values, metres")
        wanted = tolerance.to(dtype)
        coarse = wanted if cfg.stopping == "voxel" else wanted.clamp_min(cfg.coarse_tolerance)
    if differentiable:
        return _repulse_autograd(scene, cfg, beta, coarse)
    with torch.no_grad():
        # Compiled where every object is upright (the tabletop case), else torch's.
        stop = flag_of(deadline)
        if cfg.stopping == "surface":
            both = repulse_upright_surface(scene, cfg, float(beta), coarse, wanted, stop)
            if both is not None:
                check(deadline, "the end of the repulsion")
                return both
        voxel_stage = repulse_upright(scene, cfg, float(beta), coarse, stop)
        if voxel_stage is None:
            voxel_stage = _repulse_analytic(scene, cfg, beta.detach(), coarse, deadline)
        check(deadline, "the surface stage of the repulsion")
        if cfg.stopping == "voxel":
            return voxel_stage
        refined = _refine(scene, voxel_stage, cfg, float(beta), wanted, deadline)
        check(deadline, "the end of the repulsion")
        return refined


@functools.lru_cache(maxsize=16)
def _config_balance(balance: float, dtype: torch.dtype) -> Tensor:
    """A configuration's β as a 0-dim tensor of ``dtype``, clamped to [−0.999, 0.999] (made
    once per value and dtype; read, never written)."""
    return torch.tensor(balance, dtype=dtype).clamp(-0.999, 0.999)


def surface_options(cfg: RepulsionConfig, beta: float) -> dict[str, Any]:
    """The keyword arguments that the surface stage (``refinement.separate`` and its compiled
    ``separate_upright``) gets from ``cfg`` and β."""
    return {
        "distance": cfg.distance, "spacing": cfg.surface_spacing,
        "iterations": cfg.refine_iterations, "balance": beta,
        "max_translation_step": cfg.max_translation_step,
        "max_rotation_step": cfg.max_rotation_step, "coarse_stride": cfg.coarse_stride,
    }  # fmt: skip


def _refine(
    scene: SceneBatch,
    coarse: RepulsionResult,
    cfg: RepulsionConfig,
    beta: float,
    tolerance: Tensor,
    deadline: Deadline | None = None,
) -> RepulsionResult:
    """The voxel loop's result, then separated on the surfaces to ``tolerance`` (B,)."""
    moved = scene.with_poses(coarse.positions, coarse.quaternions)
    options = surface_options(cfg, beta)
    # Compiled where every object is upright (the tabletop case), else torch's (same result).
    stop = flag_of(deadline)
    snap = cfg.upright_snap
    separation = separate_upright(moved, tolerance, stop=stop, upright_snap=snap, **options)
    if separation is None:
        separation = separate(moved, tolerance, **options)
    s, k, _ = scene.packed_index()
    displacement = coarse.displacement.clone()
    displacement[s, k] += torch.cat((separation.xy, separation.yaw[:, None]), -1)
    positions, quaternions = _displaced(scene, displacement)
    return RepulsionResult(
        positions=positions,
        quaternions=quaternions,
        displacement=displacement,
        iterations=coarse.iterations + separation.iterations,
        converged=separation.separated,
        max_depth=separation.depth,
        initial_max_depth=coarse.initial_max_depth,
    )


def _repulse_analytic(
    scene: SceneBatch,
    cfg: RepulsionConfig,
    beta: Tensor,
    tolerance: Tensor,
    deadline: Deadline | None = None,
) -> RepulsionResult:
    """:func:`repulse` without a graph: column-culled voxels, closed-form ∇V (no autograd);
    ``deadline`` checked before every iteration."""
    objects = ColumnObjects.from_scene(scene, cfg.voxel_size)
    m, b = objects.sizes.shape[0], scene.num_scenes
    base_rotation, base_position, state = _LoopState.start(scene, objects, tolerance)
    upright = upright_objects(base_rotation)
    volume_element = cfg.voxel_size**3

    for step in range(cfg.max_iterations + 1):
        check(deadline, f"iteration {step} of the repulsion")
        rotations = yaw_matrix(state.yaw) @ base_rotation
        positions = base_position + torch.nn.functional.pad(state.xy, (0, 1))
        pairs = objects.candidate_pairs(positions, state.active)
        pairs, candidates = column_candidates(objects, pairs, rotations, positions, upright)
        voxel_pair, points, shape = candidate_points(candidates, cfg.voxel_size)
        terms = voxel_depths(points, shape, cfg.distance)
        entry_scene = objects.scene[pairs[:, 0]][voxel_pair]
        deepest = base_position.new_zeros(b).scatter_reduce(
            0, entry_scene, terms.depth, reduce="amax"
        )
        if state.check(deepest, step, cfg):
            break
        grad = planar_gradient(
            pairs, rotations, positions, voxel_pair, points, voxel_depth_gradient(terms), m
        )
        grad = grad * volume_element
        state.descend(grad[:, :2], grad[:, 2], beta, state.active[objects.scene], cfg)

    return _result(scene, objects, state)


def _repulse_autograd(
    scene: SceneBatch, cfg: RepulsionConfig, beta: Tensor, tolerance: Tensor
) -> RepulsionResult:
    """:func:`repulse` with the graph of every step kept (∇V by autograd, create_graph)."""
    objects = FlatObjects.from_scene(scene, cfg.voxel_size)
    b = scene.num_scenes
    base_rotation, base_position, state = _LoopState.start(scene, objects, tolerance)
    state.xy, state.yaw = state.xy.requires_grad_(), state.yaw.requires_grad_()
    volume_element = cfg.voxel_size**3

    for step in range(cfg.max_iterations + 1):
        rotations = yaw_matrix(state.yaw) @ base_rotation
        positions = base_position + torch.nn.functional.pad(state.xy, (0, 1))
        pairs = objects.candidate_pairs(positions, state.active)
        entries = PairEntries.expand(objects, pairs, rotations, positions)
        entries = entries.select(inside_entries(objects, entries, rotations, positions))
        depth = entry_depths(objects, entries, rotations, positions, cfg.distance)
        entry_scene = objects.scene[entries.voxel_penetrator]
        deepest = base_position.new_zeros(b).scatter_reduce(
            0, entry_scene, depth.detach(), reduce="amax"
        )
        if state.check(deepest, step, cfg):
            break
        potential = (depth * volume_element).sum()
        grad_xy, grad_yaw = torch.autograd.grad(
            potential, (state.xy, state.yaw), create_graph=True, allow_unused=True
        )
        grad_xy = torch.zeros_like(state.xy) if grad_xy is None else grad_xy
        grad_yaw = torch.zeros_like(state.yaw) if grad_yaw is None else grad_yaw
        state.descend(grad_xy, grad_yaw, beta, state.active[objects.scene], cfg)

    return _result(scene, objects, state)


class Repulsion(nn.Module):
    """The repulsion module with a trainable balance β (thesis §3.3).

    ``forward`` runs :func:`repulse` with ``differentiable=self.training``, so in training mode
    the pose loss back-propagates into β through every repulsion step.
    """

    def __init__(self, config: RepulsionConfig | None = None) -> None:
        super().__init__()
        self.config = config or RepulsionConfig()
        self.balance = nn.Parameter(torch.tensor(self.config.balance, dtype=torch.float64))

    def forward(self, scene: SceneBatch) -> RepulsionResult:
        return repulse(
            scene, self.config, self.balance.to(scene.dtype), differentiable=self.training
        )


__all__ = [
    "Repulsion",
    "RepulsionConfig",
    "RepulsionResult",
    "Stopping",
    "repulse",
]
