"""What a plan is for: task scores (higher is better) and success tests on predicted poses.

- ``move``: the target object's centre to a goal position (x, y), optionally its yaw to a goal
  yaw; score −(planar distance + :data:`YAW_WEIGHT`·|yaw error|); it holds within
  ``tolerance`` metres (and ``yaw_tolerance`` radians).
- ``singulate``: every pair of objects at least τ apart (planar centre distance); score
  Σ over pairs of min(distance − τ, 0) (the official score takes the worst pair only; the sum
  also rewards a push that separates another pair); it holds when the score is 0.
- a weighted combination of both (``move_weight``, ``singulate_weight``);
- workspace bounds (x, y box): every object's centre outside them costs
  :data:`BOUNDS_WEIGHT` × its distance outside, and the task holds only inside.

Positions in metres, angles in radians, world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.poses import wrap_angle, yaw_from_quaternion

#: Metres of score per radian of yaw error in ``move`` (5 cm per rad: 9° weighs like 8 mm).
YAW_WEIGHT = 0.05
#: Score per metre an object lies outside the workspace bounds.
BOUNDS_WEIGHT = 10.0


@dataclass(frozen=True)
class MoveGoal:
    """Bring object ``target`` (a slot of the scene) to ``position`` (x, y metres), and to
    ``yaw`` radians when given, within ``tolerance`` metres and ``yaw_tolerance`` radians."""

    target: int
    position: tuple[float, float]
    tolerance: float = 0.02
    yaw: float | None = None
    yaw_tolerance: float = 0.2


@dataclass(frozen=True)
class PlanTask:
    """A planning task: ``move``, ``singulate`` (τ metres) or both, weighted; optional
    ``bounds`` (x_min, y_min, x_max, y_max) metres for every object's centre."""

    move: MoveGoal | None = None
    singulate: float | None = None
    move_weight: float = 1.0
    singulate_weight: float = 1.0
    bounds: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.move is None and self.singulate is None:
            raise ValueError("a task needs a move goal, a singulation distance or both")

    def score(self, positions: Tensor, quaternions: Tensor, mask: Tensor) -> Tensor:
        """(S,) scores of S states.

        Args:
            positions: (S, N, 3) metres. quaternions: (S, N, 4) (x, y, z, w).
            mask: (N,) or (S, N) bool, the real objects.
        """
        mask = mask.expand(positions.shape[:2])
        xy = positions[..., :2]
        total = xy.new_zeros(xy.shape[0])
        if self.move is not None:
            total = total + self.move_weight * self._move_score(xy, quaternions)
        if self.singulate is not None:
            total = total + self.singulate_weight * _pair_shortfall(xy, mask, self.singulate)
        if self.bounds is not None:
            total = total - BOUNDS_WEIGHT * (_outside(xy, self.bounds) * mask).sum(-1)
        return total

    def _move_score(self, xy: Tensor, quaternions: Tensor) -> Tensor:
        goal = self.move
        assert goal is not None
        error = xy[:, goal.target] - xy.new_tensor(goal.position)
        score: Tensor = -error.norm(dim=-1)
        if goal.yaw is not None:
            score = score - YAW_WEIGHT * self._yaw_error(quaternions)
        return score

    def _yaw_error(self, quaternions: Tensor) -> Tensor:
        goal = self.move
        assert goal is not None
        assert goal.yaw is not None
        yaw = yaw_from_quaternion(quaternions[:, goal.target])
        return wrap_angle(yaw - goal.yaw).abs()

    def holds(self, positions: Tensor, quaternions: Tensor, mask: Tensor) -> Tensor:
        """(S,) bool: the task holds in each of S states (shapes as :meth:`score`)."""
        mask = mask.expand(positions.shape[:2])
        xy = positions[..., :2]
        ok = torch.ones(xy.shape[0], dtype=torch.bool)
        if self.move is not None:
            goal = self.move
            error = xy[:, goal.target] - xy.new_tensor(goal.position)
            ok &= error.norm(dim=-1) <= goal.tolerance
            if goal.yaw is not None:
                ok &= self._yaw_error(quaternions) <= goal.yaw_tolerance
        if self.singulate is not None:
            ok &= _pair_shortfall(xy, mask, self.singulate) >= 0.0
        if self.bounds is not None:
            ok &= ~((_outside(xy, self.bounds) > 0) & mask).any(-1)
        return ok


def _pair_shortfall(xy: Tensor, mask: Tensor, tau: float) -> Tensor:
    """(S,) Σ over real pairs i < j of min(‖xy_i − xy_j‖ − τ, 0) for (S, N, 2) centres."""
    n = xy.shape[1]
    distance = torch.cdist(xy, xy)
    pair = mask[:, :, None] & mask[:, None, :]
    upper = torch.ones(n, n, dtype=torch.bool).triu(1)
    short = (distance - tau).clamp(max=0.0)
    return (short * (pair & upper)).sum((-1, -2))


def _outside(xy: Tensor, bounds: tuple[float, float, float, float]) -> Tensor:
    """(S, N) metres each centre lies outside the (x_min, y_min, x_max, y_max) box."""
    low, high = xy.new_tensor(bounds[:2]), xy.new_tensor(bounds[2:])
    distance: Tensor = ((low - xy).clamp(min=0.0) + (xy - high).clamp(min=0.0)).norm(dim=-1)
    return distance
