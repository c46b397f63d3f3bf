"""Object shapes of the pushing world: official size lists, true superquadrics, surface samples.

Sizes are in metres. A box is described by its full extents (sx, sy, sz) along its own axes; a
cylinder by its radius r and full height h, with its axis along its own z. Objects stand upright:
their own z axis is world +z.

Ground-truth superquadrics follow the official SQPD-Net data: box a = half extents,
e = (0.2, 0.2); cylinder a = (r, r, h/2), e = (0.2, 1.0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Kind = Literal["box", "cylinder"]
SizeSet = Literal["known", "unknown", "fresh"]

KIND_CODES: dict[Kind, int] = {"box": 1, "cylinder": 2}
"""Integer codes stored in the dataset (0 = no object / padding)."""

# Official size lists (cm): box full extents, cylinder (radius, height). Training uses "known",
# validation and test use "unknown" (spec §4.3).
BOX_SIZES_CM: dict[str, tuple[tuple[float, float, float], ...]] = {
    "known": (
        (3.0, 7.6, 8.4), (5.6, 5.6, 5.6), (10.4, 15.0, 5.6), (9.6, 5.6, 16.0), (2.4, 15.0, 19.0),
        (12.0, 2.4, 6.0), (5.8, 6.4, 6.0), (6.4, 6.0, 2.8), (6.0, 6.2, 5.8),
    ),
    "unknown": (
        (4.0, 10.0, 11.2), (7.0, 7.0, 7.0), (7.6, 11.0, 4.0), (7.0, 4.0, 11.6), (2.0, 10.0, 13.0),
        (9.6, 2.0, 5.0), (7.6, 8.4, 8.0), (7.6, 7.0, 3.2), (4.0, 4.0, 4.0),
    ),
}  # fmt: skip
CYLINDER_SIZES_CM: dict[str, tuple[tuple[float, float], ...]] = {
    "known": (
        (3.0, 6.0), (3.0, 10.0), (2.4, 13.0), (3.6, 20.0), (4.0, 8.0), (4.0, 4.0), (4.0, 12.0),
        (2.0, 3.0), (4.0, 15.0),
    ),
    "unknown": (
        (4.4, 9.0), (4.0, 13.0), (2.0, 10.0), (2.4, 14.0), (2.0, 4.0), (3.0, 3.0), (4.4, 13.6),
        (3.0, 4.4), (3.0, 12.0),
    ),
}  # fmt: skip
_BOX_PERMUTATIONS = ((0, 1, 2), (1, 2, 0), (2, 0, 1))

# "fresh" sizes (cm) are drawn continuously over the ranges the official lists span: box extents
# 2-19 (volume at most that of the largest listed box, rounded up), cylinder radius 2-4.4 and
# height 3-20. Every draw is a size no list holds, and any face of a box can be its bottom.
FRESH_BOX_EXTENT_CM = (2.0, 19.0)
FRESH_BOX_MAX_VOLUME_CM3 = 900.0
FRESH_CYLINDER_RADIUS_CM = (2.0, 4.4)
FRESH_CYLINDER_HEIGHT_CM = (3.0, 20.0)

BOX_EXPONENTS = (0.2, 0.2)
CYLINDER_EXPONENTS = (0.2, 1.0)


@dataclass(frozen=True)
class ObjectSpec:
    """One object: its kind, its size and its material.

    Attributes:
        kind: "box" or "cylinder".
        dims: box full extents (sx, sy, sz) in m; cylinder (r, r, h) in m.
        friction: sliding friction coefficient (no unit).
        density: kg/m³.
    """

    kind: Kind
    dims: tuple[float, float, float]
    friction: float
    density: float

    @property
    def height(self) -> float:
        """Full height along the object's z axis (m)."""
        return self.dims[2]

    @property
    def sq_size(self) -> NDArray[np.float64]:
        """Superquadric half-lengths a = (a1, a2, a3) in m, shape (3,)."""
        if self.kind == "box":
            return np.array(self.dims, dtype=np.float64) / 2.0
        r, _, h = self.dims
        return np.array([r, r, h / 2.0], dtype=np.float64)

    @property
    def sq_exponents(self) -> NDArray[np.float64]:
        """Superquadric exponents (e1, e2), shape (2,)."""
        return np.array(BOX_EXPONENTS if self.kind == "box" else CYLINDER_EXPONENTS)

    @property
    def volume(self) -> float:
        """Volume in m³."""
        if self.kind == "box":
            return float(np.prod(self.dims))
        r, _, h = self.dims
        return float(np.pi * r * r * h)

    @property
    def mass(self) -> float:
        """Mass in kg."""
        return self.volume * self.density


@dataclass(frozen=True)
class MaterialRanges:
    """Uniform ranges that friction and densities are drawn from (around the official values)."""

    friction: tuple[float, float] = (0.3, 0.5)  # official 0.4
    box_density: tuple[float, float] = (590.0, 885.0)  # official 737 kg/m³, ±20 %
    cylinder_density: tuple[float, float] = (468.0, 702.0)  # official 585 kg/m³, ±20 %


def sample_object(
    rng: np.random.Generator, size_set: SizeSet, materials: MaterialRanges
) -> ObjectSpec:
    """Draw one object: kind uniform, size uniform from the official list (or, for "fresh",
    uniform over the lists' ranges), material uniform."""
    friction = float(rng.uniform(*materials.friction))
    if size_set == "fresh":
        return _fresh_object(rng, materials, friction)
    if rng.integers(2) == 0:
        sizes = BOX_SIZES_CM[size_set]
        base = sizes[int(rng.integers(len(sizes)))]
        perm = _BOX_PERMUTATIONS[int(rng.integers(3))]
        dims = tuple(base[i] / 100.0 for i in perm)
        density = float(rng.uniform(*materials.box_density))
        return ObjectSpec("box", (dims[0], dims[1], dims[2]), friction, density)
    cyl = CYLINDER_SIZES_CM[size_set]
    r, h = cyl[int(rng.integers(len(cyl)))]
    density = float(rng.uniform(*materials.cylinder_density))
    return ObjectSpec("cylinder", (r / 100.0, r / 100.0, h / 100.0), friction, density)


def _fresh_object(
    rng: np.random.Generator, materials: MaterialRanges, friction: float
) -> ObjectSpec:
    if rng.integers(2) == 0:
        while True:
            dims_cm = rng.uniform(*FRESH_BOX_EXTENT_CM, size=3)
            if np.prod(dims_cm) <= FRESH_BOX_MAX_VOLUME_CM3:
                break
        sx, sy, sz = (float(d) / 100.0 for d in dims_cm)
        return ObjectSpec("box", (sx, sy, sz), friction, float(rng.uniform(*materials.box_density)))
    r = float(rng.uniform(*FRESH_CYLINDER_RADIUS_CM)) / 100.0
    h = float(rng.uniform(*FRESH_CYLINDER_HEIGHT_CM)) / 100.0
    density = float(rng.uniform(*materials.cylinder_density))
    return ObjectSpec("cylinder", (r, r, h), friction, density)


def sample_surface(
    spec: ObjectSpec, count: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points drawn uniformly (by area) on the object's true surface, in the object frame.

    Returns:
        points (count, 3) in m and outward unit normals (count, 3), both in the object frame.
    """
    if spec.kind == "box":
        return _box_surface(np.array(spec.dims) / 2.0, count, rng)
    return _cylinder_surface(spec.dims[0], spec.dims[2] / 2.0, count, rng)


def _box_surface(
    half: NDArray[np.float64], count: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    areas = np.concatenate([areas, areas])
    face = rng.choice(6, size=count, p=areas / areas.sum())
    axis = face % 3
    sign = np.where(face < 3, 1.0, -1.0)
    pts = rng.uniform(-1.0, 1.0, size=(count, 3)) * half
    rows = np.arange(count)
    pts[rows, axis] = sign * half[axis]
    normals = np.zeros((count, 3))
    normals[rows, axis] = sign
    return pts, normals


def _cylinder_surface(
    r: float, half_h: float, count: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    side, cap = 2.0 * np.pi * r * 2.0 * half_h, np.pi * r * r
    part = rng.choice(3, size=count, p=np.array([side, cap, cap]) / (side + 2.0 * cap))
    theta = rng.uniform(0.0, 2.0 * np.pi, size=count)
    rad = np.where(part == 0, r, r * np.sqrt(rng.uniform(0.0, 1.0, size=count)))
    z = np.where(part == 0, rng.uniform(-half_h, half_h, size=count), 0.0)
    z = np.where(part == 1, half_h, np.where(part == 2, -half_h, z))
    pts = np.stack([rad * np.cos(theta), rad * np.sin(theta), z], axis=1)
    normals = np.zeros((count, 3))
    normals[part == 0, 0] = np.cos(theta[part == 0])
    normals[part == 0, 1] = np.sin(theta[part == 0])
    normals[part == 1, 2] = 1.0
    normals[part == 2, 2] = -1.0
    return pts, normals


def footprint_polygon(
    spec: ObjectSpec, xy: NDArray[np.float64], yaw: float, margin: float = 0.0, sides: int = 24
) -> NDArray[np.float64]:
    """Convex polygon (K, 2) around the object's footprint at (xy, yaw), grown by ``margin`` (m).

    A cylinder's circle is replaced by the circumscribed ``sides``-gon (conservative for overlap
    tests; 24 sides add at most 0.9 % of the radius).
    """
    if spec.kind == "box":
        hx, hy = spec.dims[0] / 2.0 + margin, spec.dims[1] / 2.0 + margin
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    else:
        k = sides
        rad = (spec.dims[0] + margin) / np.cos(np.pi / k)
        ang = np.arange(k) * 2.0 * np.pi / k
        local = rad * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    out: NDArray[np.float64] = local @ rot.T + xy
    return out


def polygons_overlap(p: NDArray[np.float64], q: NDArray[np.float64]) -> bool:
    """Separating-axis test for two convex polygons given as (K, 2) vertex arrays in order."""
    for poly in (p, q):
        edges = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pp, qq = p @ axes.T, q @ axes.T
        if np.any((pp.max(axis=0) < qq.min(axis=0)) | (qq.max(axis=0) < pp.min(axis=0))):
            return False
    return True
