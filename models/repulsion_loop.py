"""The repulsion loop's settings, state and result, shared by its torch and compiled forms.

:mod:`sqpd.models.repulsion` runs the loop (and is the public module); the compiled voxel loop
(:mod:`sqpd.models.repulsion_kernel`) fills the same state and result. Metres, radians, world
frame, quaternions (x, y, z, w).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.columns import ColumnObjects
from sqpd.models.configs import RepulsionConfig
from sqpd.models.penetration import FlatObjects
from sqpd.models.poses import clip_norm, quaternion_to_matrix, yaw_quaternion_product
from sqpd.models.scene import SceneBatch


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
