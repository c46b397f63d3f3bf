"""The planner's push height does not tip narrow objects over, in real MuJoCo: a plank pushed
across its thin side at the level-1 height tips (the push the planner used to choose, which
the dynamics never learned); the planner lowers it to level 0, which slides it upright; a wide
box keeps level 1 and stays upright."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sqpd.client.sim.objects import ObjectSpec
from sqpd.client.sim.push import execute_push
from sqpd.client.sim.task import PushAction, yaw_quaternion
from sqpd.client.sim.world import TABLE_TOP, Physics, PhysicsParams
from sqpd.models.evaluation.planning import PUSH_SPEED, perceive
from sqpd.models.planning.candidates import (
    HEIGHT_STEP,
    TIP_ABOVE_TABLE,
    built_levels,
    push_starts,
)

#: Half-lengths 1.2 × 7.5 × 9.5 cm (an official box size), friction at the simulator's top.
PLANK = ObjectSpec("box", (0.024, 0.15, 0.19), friction=0.5, density=737.0)
WIDE_BOX = ObjectSpec("box", (0.08, 0.08, 0.15), friction=0.5, density=737.0)


def _settled(spec: ObjectSpec) -> Physics:
    """``spec`` alone on the table at (0.4, 0), yaw 0, settled."""
    physics = Physics.build([spec], PhysicsParams())
    physics.set_poses(np.array([[0.4, 0.0, TABLE_TOP + spec.height / 2]]),
                      yaw_quaternion(np.zeros(1)))  # fmt: skip
    physics.settle()
    return physics


def _tilt_after(physics: Physics, start: np.ndarray) -> float:
    """Push along +x from ``start``; the object's tilt from upright afterwards, radians."""
    execute_push(physics, PushAction(-1, 0, 0.0, start, 0.10, PUSH_SPEED))
    physics.settle()
    _, quaternions = physics.poses()
    return 2 * math.asin(min(1.0, float(np.linalg.norm(quaternions[0, :2]))))


@pytest.mark.parametrize(("spec", "level"), [(PLANK, 0), (WIDE_BOX, 1)])
def test_the_planner_pushes_low_enough_not_to_tip(spec: ObjectSpec, level: int) -> None:
    physics = _settled(spec)
    one = torch.zeros(1, dtype=torch.long)
    start, _ = push_starts(perceive([spec], physics), one, one, one + 1, one, TABLE_TOP)
    assert built_levels(start, TABLE_TOP).tolist() == [level]  # level 1 asked for
    assert _tilt_after(physics, start[0].double().numpy()) < 0.05  # still upright


def test_a_plank_pushed_at_level_one_tips_over() -> None:
    start = np.array([0.4 - 0.012 - 0.03, 0.0, TABLE_TOP + TIP_ABOVE_TABLE + HEIGHT_STEP])
    assert _tilt_after(_settled(PLANK), start) > 1.0
