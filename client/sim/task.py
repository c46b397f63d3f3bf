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

    ``contact_gap`` = (lo, hi) makes the placement *packed* instead: every object after the first
    is put against an object already placed, at a gap drawn uniformly in [lo, hi] (m), and
    stays at least lo from the others (:func:`sample_packed_placement`); ``gap`` is then unused.
    """

    square: float = 0.24
    gap: float = 0.005
    border: float = 0.01
    tries: int = 200
    contact_gap: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.contact_gap is not None:
            lo, hi = self.contact_gap
            if not 0.0 <= lo <= hi:
                raise ValueError(f"contact gap must be 0 <= lo <= hi (m), got {self.contact_gap}")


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
    if cfg.contact_gap is not None:
        return sample_packed_placement(objects, rng, cfg)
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


#: Sides of a cylinder's footprint polygon in packed placements: the circumscribed 96-gon lies at
#: most 0.05 % of the radius (0.02 mm) outside the circle, so the drawn gaps are the true ones.
PACKED_SIDES = 96


def _inside(poly: NDArray[np.float64], border: float) -> bool:
    lo, hi = np.array(WORKSPACE_MIN[:2]) + border, np.array(WORKSPACE_MAX[:2]) - border
    return bool(np.all(poly >= lo) and np.all(poly <= hi))


def _contact_distance(
    anchor: NDArray[np.float64], spec: ObjectSpec, start: NDArray[np.float64],
    direction: NDArray[np.float64], yaw: float, margin: float, reach: float,
) -> float:  # fmt: skip
    """How far from ``start`` along ``direction`` the footprint of ``spec`` (grown by
    ``margin``) just clears the polygon ``anchor``: bisection, 0.1 µm. The set of distances that
    overlap is an interval holding 0 (a ray through a convex Minkowski difference)."""
    inner, outer = 0.0, reach
    while outer - inner > 1e-7:
        mid = 0.5 * (inner + outer)
        poly = footprint_polygon(spec, start + mid * direction, yaw, margin, PACKED_SIDES)
        inner, outer = (mid, outer) if polygons_overlap(anchor, poly) else (inner, mid)
    return outer


def sample_packed_placement(
    objects: list[ObjectSpec], rng: np.random.Generator, cfg: PlacementConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Upright poses of objects in contact (``cfg.contact_gap`` = (lo, hi), m).

    The first centre is uniform in the square, as :func:`sample_placement`; each next object
    gets a uniform yaw and a gap g uniform in [lo, hi], and is slid in from a uniform direction
    towards a uniformly chosen placed object until its footprint is g from that object's; it is
    kept when it stays lo from every other object, inside the workspace and with its centre in
    the square. Returns and raises as :func:`sample_placement`.
    """
    assert cfg.contact_gap is not None
    lo, hi = cfg.contact_gap
    centre, half = np.array(WORKSPACE_CENTRE), cfg.square / 2.0
    reach = sum(np.hypot(s.dims[0], s.dims[1]) for s in objects) + 2.0 * hi + 0.01
    for _ in range(50):
        xys, yaws = [centre + rng.uniform(-half, half, size=2)], [float(rng.uniform(0, 2 * np.pi))]
        if not _inside(footprint_polygon(objects[0], xys[0], yaws[0], 0.0, PACKED_SIDES),
                       cfg.border):  # fmt: skip
            continue
        for spec in objects[1:]:
            for _ in range(cfg.tries):
                j = int(rng.integers(len(xys)))
                angle, yaw = rng.uniform(0.0, 2.0 * np.pi, size=2)
                gap = float(rng.uniform(lo, hi))
                u = np.array([np.cos(angle), np.sin(angle)])
                anchor = footprint_polygon(objects[j], xys[j], yaws[j], gap / 2.0, PACKED_SIDES)
                d = _contact_distance(anchor, spec, xys[j], u, float(yaw), gap / 2.0, reach)
                xy = xys[j] + d * u
                poly = footprint_polygon(spec, xy, float(yaw), lo / 2.0, PACKED_SIDES)
                others = (
                    footprint_polygon(objects[k], xys[k], yaws[k], lo / 2.0, PACKED_SIDES)
                    for k in range(len(xys))
                    if k != j
                )
                if (np.all(np.abs(xy - centre) <= half) and _inside(poly, cfg.border)
                        and not any(polygons_overlap(poly, q) for q in others)):  # fmt: skip
                    xys.append(xy)
                    yaws.append(float(yaw))
                    break
            else:
                break
        if len(xys) == len(objects):
            z = np.array([TABLE_TOP + s.height / 2.0 for s in objects])
            return np.column_stack([np.array(xys), z]), np.array(yaws)
    raise RuntimeError("could not place the objects in contact")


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
