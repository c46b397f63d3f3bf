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

from dataclasses import dataclass
from typing import Literal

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
from sqpd.models.penetration import Distance, FlatObjects, PairEntries, entry_depths, inside_entries
from sqpd.models.poses import quaternion_to_matrix, yaw_matrix
from sqpd.models.refinement import SURFACE_SPACING, separate
from sqpd.models.scene import SceneBatch

Stopping = Literal["surface", "voxel"]
"""When a scene counts as separated: on the surface samples (default) or on the voxel centres
(the thesis)."""


@dataclass(frozen=True)
class RepulsionConfig:
    """Settings of the repulsion module; the defaults are the measured choices (bench/RESULTS.md).

    Attributes:
        voxel_size: voxel edge d of the object-centric voxels, metres.
        step_weight: ε, the gradient step weight, in 1/m² for translation (V is in m⁴, its
            gradient in m³, a step in m).
        balance: initial β in (−1, 1); (1 + β) scales translation steps, (1 − β) yaw steps.
        tolerance: the deepest penetration left when a scene counts as separated, metres:
            measured on the surface samples (``stopping="surface"``) or on the voxel centres
            (``stopping="voxel"``, δ_p,eps of the thesis, 0.5 cm there).
        max_iterations: cap on gradient steps per scene.
        max_translation_step: largest translation of one object in one step, metres, or None.
            Contacts with large areas have large gradients; the cap keeps a fixed ε from
            throwing such objects far past the point where they separate.
        max_rotation_step: largest yaw change of one object in one step, radians, or None.
        distance: the depth measure of δ_p: ``"radial"`` is the thesis's eq. 2.1.3;
            ``"normalized"`` corrects it by the angle between ray and surface normal, which
            makes it close to the Euclidean depth (see ``geometry.normalized_distance``).
        stopping: ``"surface"``: the voxel loop, then the separation on the surfaces to
            ``tolerance``; ``"voxel"``: the thesis's rule, the voxel loop to ``tolerance``.
        coarse_tolerance: with ``stopping="surface"``, the deepest voxel penetration at which
            the voxel loop hands over to the surface stage, metres.
        surface_spacing: distance between surface samples, metres.
        refine_iterations: cap on the surface stage's steps per scene.
    """

    voxel_size: float = 0.005
    step_weight: float = 200.0
    balance: float = 1e-10
    tolerance: float = 0.001
    max_iterations: int = 50
    max_translation_step: float | None = 0.005
    max_rotation_step: float | None = 0.2
    distance: Distance = "normalized"
    stopping: Stopping = "surface"
    coarse_tolerance: float = 0.005
    surface_spacing: float = SURFACE_SPACING
    refine_iterations: int = 30

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if not self.step_weight > 0:
            raise ValueError(f"step_weight must be positive, got {self.step_weight}")
        if not -1.0 < self.balance < 1.0:
            raise ValueError(f"balance must lie in (-1, 1), got {self.balance}")
        for name in ("tolerance", "coarse_tolerance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.surface_spacing > 0:
            raise ValueError(f"surface_spacing must be positive, got {self.surface_spacing}")
        for name in ("max_iterations", "refine_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.stopping not in ("surface", "voxel"):
            raise ValueError(f"stopping must be 'surface' or 'voxel', got {self.stopping!r}")
        if self.distance not in ("radial", "normalized"):
            raise ValueError(f"distance must be 'radial' or 'normalized', got {self.distance!r}")
        for name in ("max_translation_step", "max_rotation_step"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive or None, got {value}")


@dataclass(frozen=True)
class RepulsionResult:
    """What :func:`repulse` returns; shapes follow the input :class:`SceneBatch`.

    Attributes:
        positions: (B, N, 3) adjusted positions, metres, world frame.
        quaternions: (B, N, 4) adjusted orientations (x, y, z, w), world frame.
        displacement: (B, N, 3) each object's (Δx, Δy, Δyaw) in metres and radians.
        iterations: (B,) steps taken (voxel loop and surface stage together).
        converged: (B,) True where the deepest penetration reached ``tolerance``; False where
            the iteration cap stopped the scene first.
        max_depth: (B,) deepest penetration after repulsion, metres, as the stopping rule
            measures it (surface samples, or voxel centres).
        initial_max_depth: (B,) deepest voxel penetration before, metres.
    """

    positions: Tensor
    quaternions: Tensor
    displacement: Tensor
    iterations: Tensor
    converged: Tensor
    max_depth: Tensor
    initial_max_depth: Tensor


def _yaw_quaternion_product(yaw: Tensor, q: Tensor) -> Tensor:
    """q_z(yaw) ⊗ q for (..., ) yaw and (..., 4) quaternions (x, y, z, w)."""
    half = 0.5 * yaw
    c, s = torch.cos(half), torch.sin(half)
    x, y, z, w = q.unbind(-1)
    # Hamilton product with (0, 0, s, c): rotation about world z applied after q.
    return torch.stack((c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z), dim=-1)


def _clip_norm(step: Tensor, limit: float | None) -> Tensor:
    if limit is None:
        return step
    norm = step.norm(dim=-1, keepdim=True)
    clipped: Tensor = step * (limit / norm.clamp_min(limit))
    return clipped


def repulse(
    scene: SceneBatch,
    config: RepulsionConfig | None = None,
    balance: Tensor | None = None,
    differentiable: bool = False,
    tolerance: Tensor | None = None,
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
            same result up to float rounding: compiled (:mod:`sqpd.models.repulsion_kernel`)
            when every object is upright, else in torch (:mod:`sqpd.models.columns`).
        tolerance: (B,) each scene's tolerance, metres, instead of ``config.tolerance``.

    Returns:
        The adjusted poses, per-object displacements, iterations, convergence flags and the
        deepest penetration before and after.
    """
    cfg = config or RepulsionConfig()
    dtype = scene.dtype
    beta = torch.as_tensor(cfg.balance if balance is None else balance, dtype=dtype)
    if beta.ndim != 0 or not bool(torch.isfinite(beta)):
        raise ValueError(f"balance must be a finite scalar, got {beta}")
    beta = beta.clamp(-0.999, 0.999)
    b = scene.num_scenes
    wanted = torch.full((b,), cfg.tolerance, dtype=dtype) if tolerance is None else tolerance
    if wanted.shape != (b,) or not bool((wanted >= 0).all()):
        raise ValueError(f"tolerance must be ({b},) non-negative values, metres")
    wanted = wanted.to(dtype)
    coarse = wanted if cfg.stopping == "voxel" else wanted.clamp_min(cfg.coarse_tolerance)
    if differentiable:
        return _repulse_autograd(scene, cfg, beta, coarse)
    with torch.no_grad():
        from sqpd.models.repulsion_kernel import repulse_upright  # imports this module

        # The compiled loop where every object is upright (the tabletop case), else torch's.
        voxel_stage = repulse_upright(scene, cfg, float(beta), coarse)
        if voxel_stage is None:
            voxel_stage = _repulse_analytic(scene, cfg, beta.detach(), coarse)
        if cfg.stopping == "voxel":
            return voxel_stage
        return _refine(scene, voxel_stage, cfg, float(beta), wanted)


def _refine(
    scene: SceneBatch, coarse: RepulsionResult, cfg: RepulsionConfig, beta: float, tolerance: Tensor
) -> RepulsionResult:
    """The voxel loop's result, then separated on the surfaces to ``tolerance`` (B,)."""
    separation = separate(
        scene.with_poses(coarse.positions, coarse.quaternions), tolerance,
        distance=cfg.distance, spacing=cfg.surface_spacing, iterations=cfg.refine_iterations,
        balance=beta, max_translation_step=cfg.max_translation_step,
        max_rotation_step=cfg.max_rotation_step,
    )  # fmt: skip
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


@dataclass
class _LoopState:
    """The bookkeeping of the repulsion loop; (B,) per scene, poses (M, 2) and (M,).

    xy: planar offsets, metres. yaw: turns about world z, radians. active: scenes still moving.
    """

    xy: Tensor
    yaw: Tensor
    active: Tensor
    iterations: Tensor
    converged: Tensor
    depth_now: Tensor
    initial_depth: Tensor
    tolerance: Tensor

    @staticmethod
    def start(
        scene: SceneBatch, objects: FlatObjects | ColumnObjects, tolerance: Tensor
    ) -> tuple[Tensor, Tensor, _LoopState]:
        """The (M, 3, 3) rotations and (M, 3) positions of the M packed objects as given, and
        the state of zero offsets; ``tolerance`` (B,) is each scene's voxel rule, metres."""
        rotation = quaternion_to_matrix(scene.quaternions[objects.scene, objects.slot])
        position = scene.positions[objects.scene, objects.slot]
        m, b = position.shape[0], scene.num_scenes
        state = _LoopState(
            xy=position.new_zeros((m, 2)),
            yaw=position.new_zeros(m),
            active=torch.ones(b, dtype=torch.bool),
            iterations=torch.zeros(b, dtype=torch.long),
            converged=torch.zeros(b, dtype=torch.bool),
            depth_now=position.new_zeros(b),
            initial_depth=position.new_zeros(b),
            tolerance=tolerance,
        )
        return rotation, position, state

    def check(self, deepest: Tensor, step: int, cfg: RepulsionConfig) -> bool:
        """Record the (B,) deepest penetration of this step; True when the loop must stop."""
        self.depth_now = torch.where(self.active, deepest, self.depth_now)
        if step == 0:
            self.initial_depth = self.depth_now.clone()
        done = self.active & (self.depth_now <= self.tolerance)
        self.converged |= done
        self.active &= ~done
        return step == cfg.max_iterations or not bool(self.active.any())

    def descend(
        self, grad_xy: Tensor, grad_yaw: Tensor, beta: Tensor, moving: Tensor, cfg: RepulsionConfig
    ) -> None:
        """One capped gradient step of the (M,) ``moving`` objects; (M, 2) and (M,) gradients."""
        delta_xy = _clip_norm((1 + beta) * cfg.step_weight * grad_xy, cfg.max_translation_step)
        delta_yaw = _clip_norm(
            ((1 - beta) * cfg.step_weight * grad_yaw)[:, None], cfg.max_rotation_step
        )[:, 0]
        self.xy = self.xy - torch.where(moving[:, None], delta_xy, torch.zeros_like(delta_xy))
        self.yaw = self.yaw - torch.where(moving, delta_yaw, torch.zeros_like(delta_yaw))
        self.iterations += self.active.long()


def _repulse_analytic(
    scene: SceneBatch, cfg: RepulsionConfig, beta: Tensor, tolerance: Tensor
) -> RepulsionResult:
    """:func:`repulse` without a graph: column-culled voxels, closed-form ∇V (no autograd)."""
    objects = ColumnObjects.from_scene(scene, cfg.voxel_size)
    m, b = objects.sizes.shape[0], scene.num_scenes
    base_rotation, base_position, state = _LoopState.start(scene, objects, tolerance)
    upright = upright_objects(base_rotation)
    volume_element = cfg.voxel_size**3

    for step in range(cfg.max_iterations + 1):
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


def _displaced(scene: SceneBatch, displacement: Tensor) -> tuple[Tensor, Tensor]:
    """The poses of ``scene`` moved by (B, N, 3) (Δx, Δy, Δyaw); bit-identical where zero."""
    moved = (displacement != 0).any(-1)
    shifted = scene.positions + torch.nn.functional.pad(displacement[..., :2], (0, 1))
    turned = _yaw_quaternion_product(displacement[..., 2], scene.quaternions)
    return (torch.where(moved[..., None], shifted, scene.positions),
            torch.where(moved[..., None], turned, scene.quaternions))  # fmt: skip


def _result(
    scene: SceneBatch, objects: FlatObjects | ColumnObjects, state: _LoopState
) -> RepulsionResult:
    """The result of the loop: offsets applied to the input poses (bit-identical if none)."""
    s, k = objects.scene, objects.slot
    displacement = scene.positions.new_zeros((*scene.mask.shape, 3))
    displacement = displacement.index_put((s, k), torch.cat((state.xy, state.yaw[:, None]), -1))
    positions, quaternions = _displaced(scene, displacement)
    return RepulsionResult(
        positions=positions,
        quaternions=quaternions,
        displacement=displacement,
        iterations=state.iterations,
        converged=state.converged,
        max_depth=state.depth_now,
        initial_max_depth=state.initial_depth,
    )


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
