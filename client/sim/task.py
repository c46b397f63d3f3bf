"""The pushing task: random upright placements and random pushes, from an explicit Generator.

World frame = robot base frame, metres; angles in radians. Nothing here steps the physics: it
only samples (and, for a push start, asks the Physics whether the pusher would touch an object).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.objects import ObjectSpec, footprint_polygon, polygons_overlap
from sqpd.client.sim.world import (
    PUSHER_RADIUS,
    TABLE_TOP,
    WORKSPACE_CENTRE,
    WORKSPACE_MAX,
    WORKSPACE_MIN,
    Simulator,
)

PUSH_OFFSETS = (0.0, 0.02, 0.04, 0.06)
"""Extra start distances (m) beyond min(a1, a2) + 1 cm, as the official generator."""
HEIGHT_STEP = 0.048
"""Spacing of the pusher height levels (m), as the official generator."""


@dataclass(frozen=True)
class PlacementConfig:
    """Where objects are dropped.

    Centres are uniform in a square of side ``square`` (m) around the workspace centre, with
    footprints at least ``gap`` (m) apart and ``border`` (m) inside the workspace.
    """

    square: float = 0.24
    gap: float = 0.005
    border: float = 0.01
    tries: int = 200


@dataclass(frozen=True)
class PushAction:
    """One push, world frame.

    Attributes:
        object_index: which object the push aims at (its centre is on the push line).
        direction_index: k in 0..7, angle = k·π/4.
        angle: push direction angle about world z (rad).
        offset: the extra start distance (m), one of ``PUSH_OFFSETS``.
        start: pusher tip centre at the start (3,), m.
        distance: travel (m).
        speed: pusher speed (m/s).
    """

    object_index: int
    direction_index: int
    offset: float
    start: NDArray[np.float64]
    distance: float
    speed: float

    @property
    def angle(self) -> float:
        return float(self.direction_index * np.pi / 4.0)

    @property
    def direction(self) -> NDArray[np.float64]:
        """Unit push direction (3,), horizontal."""
        return np.array([np.cos(self.angle), np.sin(self.angle), 0.0])


def sample_placement(
    objects: list[ObjectSpec], rng: np.random.Generator, cfg: PlacementConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Non-overlapping upright poses on the table.

    Returns:
        positions (N, 3) m with each centre at table top + h/2, and yaws (N,) rad.
    Raises:
        RuntimeError: when no placement is found (objects too large for the square).
    """
    lo, hi = np.array(WORKSPACE_MIN[:2]), np.array(WORKSPACE_MAX[:2])
    centre = np.array(WORKSPACE_CENTRE)
    for _ in range(50):
        polys: list[NDArray[np.float64]] = []
        xys, yaws = [], []
        for spec in objects:
            for _ in range(cfg.tries):
                xy = centre + rng.uniform(-cfg.square / 2.0, cfg.square / 2.0, size=2)
                yaw = float(rng.uniform(0.0, 2.0 * np.pi))
                poly = footprint_polygon(spec, xy, yaw, cfg.gap / 2.0)
                inside = np.all(poly >= lo + cfg.border) and np.all(poly <= hi - cfg.border)
                if inside and not any(polygons_overlap(poly, p) for p in polys):
                    polys.append(poly)
                    xys.append(xy)
                    yaws.append(yaw)
                    break
            else:
                break
        if len(xys) == len(objects):
            z = np.array([TABLE_TOP + s.height / 2.0 for s in objects])
            pos = np.column_stack([np.array(xys).reshape(-1, 2), z])
            return pos, np.array(yaws)
    raise RuntimeError("could not place the objects without overlap")


def yaw_quaternion(yaw: NDArray[np.float64]) -> NDArray[np.float64]:
    """Quaternions (N, 4) xyzw of rotations by ``yaw`` (N,) rad about world z."""
    zeros = np.zeros_like(yaw)
    return np.stack([zeros, zeros, np.sin(yaw / 2.0), np.cos(yaw / 2.0)], axis=1)


def sample_push(
    physics: Simulator,
    rng: np.random.Generator,
    distance: float = 0.10,
    speed: float = 0.075,
    attempts: int = 50,
    clearance: float = 0.001,
) -> PushAction | None:
    """Draw a push at the current state; None when ``attempts`` draws all start inside an object.

    Object uniform; direction k·π/4 with k uniform in 0..7; start = centre −
    (min(a1, a2) + 1 cm + offset)·direction with offset uniform in ``PUSH_OFFSETS``; tip height
    uniform over the levels table + r + 2 mm + j·4.8 cm that stay 2 cm below the object's top.
    A draw whose pusher (tip and shaft) comes within ``clearance`` of any object is re-drawn.
    """
    positions, _ = physics.poses()
    base_z = TABLE_TOP + PUSHER_RADIUS + 0.002
    for _ in range(attempts):
        i = int(rng.integers(len(physics.objects)))
        k = int(rng.integers(8))
        offset = float(PUSH_OFFSETS[int(rng.integers(len(PUSH_OFFSETS)))])
        spec = physics.objects[i]
        top = positions[i, 2] + spec.height / 2.0
        levels = int(np.floor(max(0.0, top - 0.02 - base_z) / HEIGHT_STEP)) + 1
        level = int(rng.integers(levels))
        a = spec.sq_size
        angle = k * np.pi / 4.0
        d = np.array([np.cos(angle), np.sin(angle), 0.0])
        start = positions[i] - (min(a[0], a[1]) + 0.01 + offset) * d
        start[2] = base_z + level * HEIGHT_STEP
        physics.set_pusher(start, angle)
        if not physics.pusher_touches(clearance):
            return PushAction(i, k, offset, start, distance, speed)
    return None
