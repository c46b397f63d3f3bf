"""Executing a push kinematically and judging its outcome.

The pusher's tip moves in a straight line at a fixed speed, one position per fixed timestep,
then backs off 1 cm, is parked out of the scene and the objects settle. World frame, metres.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.task import PushAction
from sqpd.client.sim.world import (
    TABLE_CENTRE,
    TABLE_HALF,
    TABLE_TOP,
    WORKSPACE_MAX,
    WORKSPACE_MIN,
    Simulator,
)


class PushStatus(enum.IntEnum):
    """Outcome of a push, stored as an int8 in the dataset."""

    OK = 0
    TIPPED = 1  # an object tilted more than 10° or its centre rose/sank more than 5 mm
    DROPPED = 2  # an object left the table top
    LEFT_WORKSPACE = 3  # an object's centre left the workspace bounds (still on the table)
    NO_START = 4  # every drawn start touched an object; nothing was pushed


MOVE_TOL = 0.001
"""An object counts as moved when its centre moved more than 1 mm or it turned more than 1°."""


@dataclass(frozen=True)
class PushTiming:
    """Simulated seconds spent in the push itself and in settling afterwards."""

    push: float
    settle: float


def execute_push(physics: Simulator, action: PushAction) -> PushTiming:
    """Drive the pusher along ``action`` and let the scene settle."""
    dt = physics.params.timestep
    d = action.direction
    step_len = action.speed * dt
    n = int(np.ceil(action.distance / step_len))
    t0 = physics.time
    for j in range(1, n + 1):
        physics.set_pusher(action.start + d * min(j * step_len, action.distance), action.angle)
        physics.step()
    end = action.start + d * action.distance
    for j in range(1, int(np.ceil(0.01 / step_len)) + 1):
        physics.set_pusher(end - d * min(j * step_len, 0.01), action.angle)
        physics.step()
    physics.park_pusher()
    t1 = physics.time
    settle = physics.settle()
    return PushTiming(t1 - t0, settle)


def tilt_angles(quats_xyzw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle (rad) between each object's own z axis and world z, quaternions (N, 4) xyzw."""
    x, y = quats_xyzw[:, 0], quats_xyzw[:, 1]
    zz = 1.0 - 2.0 * (x * x + y * y) / np.maximum(np.sum(quats_xyzw**2, axis=1), 1e-12)
    return np.asarray(np.arccos(np.clip(zz, -1.0, 1.0)))


def yaw_change(q0: NDArray[np.float64], q1: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation angle (rad) between two sets of quaternions (N, 4) xyzw."""
    dot = np.abs(np.sum(q0 * q1, axis=1))
    return np.asarray(2.0 * np.arccos(np.clip(dot, -1.0, 1.0)))


def classify(
    pos0: NDArray[np.float64],
    quat0: NDArray[np.float64],
    pos1: NDArray[np.float64],
    quat1: NDArray[np.float64],
) -> tuple[PushStatus, bool]:
    """Status of a push from poses before (0) and after (1); and whether any object moved.

    positions (N, 3) m, quaternions (N, 4) xyzw, world frame.
    """
    moved = bool(
        np.any(np.linalg.norm(pos1 - pos0, axis=1) > MOVE_TOL)
        or np.any(yaw_change(quat0, quat1) > np.deg2rad(1.0))
    )
    lo, hi = np.array(TABLE_CENTRE) - TABLE_HALF[:2], np.array(TABLE_CENTRE) + TABLE_HALF[:2]
    xy = pos1[:, :2]
    if np.any(pos1[:, 2] < TABLE_TOP) or np.any((xy < lo) | (xy > hi)):
        return PushStatus.DROPPED, moved
    if np.any(tilt_angles(quat1) > np.deg2rad(10.0)) or np.any(
        np.abs(pos1[:, 2] - pos0[:, 2]) > 0.005
    ):
        return PushStatus.TIPPED, moved
    if np.any((xy < np.array(WORKSPACE_MIN[:2])) | (xy > np.array(WORKSPACE_MAX[:2]))):
        return PushStatus.LEFT_WORKSPACE, moved
    return PushStatus.OK, moved
