"""The repulsion loop's settings, state and result, shared by its torch and compiled forms.

:mod:`sqpd.models.repulsion` runs the loop (and is the public module); the compiled voxel loop
(:mod:`sqpd.models.repulsion_kernel`) fills the same state and result. Metres, radians, world
frame, quaternions (x, y, z, w).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from sqpd.models.columns import ColumnObjects
from sqpd.models.penetration import Distance, FlatObjects
from sqpd.models.poses import clip_norm, quaternion_to_matrix, yaw_quaternion_product
from sqpd.models.refinement import SURFACE_SPACING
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
        delta_xy = clip_norm((1 + beta) * cfg.step_weight * grad_xy, cfg.max_translation_step)
        delta_yaw = clip_norm(
            ((1 - beta) * cfg.step_weight * grad_yaw)[:, None], cfg.max_rotation_step
        )[:, 0]
        self.xy = self.xy - torch.where(moving[:, None], delta_xy, torch.zeros_like(delta_xy))
        self.yaw = self.yaw - torch.where(moving, delta_yaw, torch.zeros_like(delta_yaw))
        self.iterations += self.active.long()


def _displaced(scene: SceneBatch, displacement: Tensor) -> tuple[Tensor, Tensor]:
    """The poses of ``scene`` moved by (B, N, 3) (Δx, Δy, Δyaw); bit-identical where zero."""
    moved = (displacement != 0).any(-1)
    shifted = scene.positions + torch.nn.functional.pad(displacement[..., :2], (0, 1))
    turned = yaw_quaternion_product(displacement[..., 2], scene.quaternions)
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
