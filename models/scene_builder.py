"""Seeded random tabletop scenes for tests, benchmarks and evaluation (one builder for all).

Objects are upright boxes and cylinders with the official size ranges (box full extents 2–19 cm;
cylinder radius 2–4.4 cm, height 3–20 cm) and the official superquadric encoding (box:
a = half extents, e = (0.2, 0.2); cylinder: a = (r, r, h/2), e = (0.2, 1.0)). They stand on a
table whose top is at ``table_z``. Each new object is placed against one already placed, along a
random direction, at the distance where their footprints touch, minus a sampled penetration
depth (penetrating scenes) or plus a sampled gap (separated scenes).

Frames and units: world frame, metres, quaternions (x, y, z, w).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from sqpd.models.scene import SceneBatch

F64 = NDArray[np.float64]

BOX_EXPONENTS = (0.2, 0.2)
CYLINDER_EXPONENTS = (0.2, 1.0)
_NORMALS = np.stack(
    [np.cos(np.linspace(0, 2 * np.pi, 720, endpoint=False)),
     np.sin(np.linspace(0, 2 * np.pi, 720, endpoint=False))], axis=-1
)  # fmt: skip


@dataclass(frozen=True)
class SceneSpec:
    """What kind of scenes to build.

    Attributes:
        min_objects, max_objects: object count per scene, drawn uniformly in this range.
        penetration: (low, high) depth in metres by which each new object overlaps the object
            it is placed against, or None for scenes without penetration.
        gap: (low, high) clearance in metres for scenes without penetration.
        box_fraction: probability that an object is a box rather than a cylinder.
        table_z: height of the table top, metres.
    """

    min_objects: int = 2
    max_objects: int = 4
    penetration: tuple[float, float] | None = (0.002, 0.02)
    gap: tuple[float, float] = (0.005, 0.03)
    box_fraction: float = 0.5
    table_z: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        if self.penetration is not None and not 0 <= self.penetration[0] <= self.penetration[1]:
            raise ValueError(
                f"penetration must be (low, high) with 0 <= low <= high, got {self.penetration}"
            )
        if not 0 <= self.gap[0] <= self.gap[1]:
            raise ValueError(f"gap must be (low, high) with 0 <= low <= high, got {self.gap}")
        if not 0 <= self.box_fraction <= 1:
            raise ValueError(f"box_fraction must lie in [0, 1], got {self.box_fraction}")


def random_shape(rng: np.random.Generator, box_fraction: float) -> tuple[F64, F64]:
    """One random box or cylinder: (size a (3,), exponents e (2,)) in the official encoding."""
    if rng.random() < box_fraction:
        return rng.uniform(0.02, 0.19, size=3) / 2, np.array(BOX_EXPONENTS)
    radius, height = rng.uniform(0.02, 0.044), rng.uniform(0.03, 0.20)
    return np.array([radius, radius, height / 2]), np.array(CYLINDER_EXPONENTS)


def footprint(size: F64, exponents: F64, yaw: float, samples: int = 256) -> F64:
    """(samples, 2) boundary of an upright superquadric's widest horizontal section, world xy
    relative to its centre, metres."""
    omega = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    c, s = np.cos(omega), np.sin(omega)
    e2 = exponents[1]
    local = np.stack(
        [size[0] * np.sign(c) * np.abs(c) ** e2, size[1] * np.sign(s) * np.abs(s) ** e2], axis=-1
    )
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    result: F64 = local @ rot.T
    return result


def contact_distance(first: F64, second: F64, direction: F64) -> float:
    """Centre distance along ``direction`` (unit (2,)) at which two footprints just touch.

    It is the radial function of the Minkowski difference ``first ⊕ (−second)``, computed from
    its support function ``h(n) = h_first(n) + h_second(−n)`` as ``min h(n) / (n · u)``.
    """
    support = (_NORMALS @ first.T).max(-1) + (-(_NORMALS @ second.T)).max(-1)
    cosine = _NORMALS @ direction
    ahead = cosine > 1e-6
    return float((support[ahead] / cosine[ahead]).min())


def _place_scene(rng: np.random.Generator, count: int, spec: SceneSpec) -> tuple[F64, ...] | None:
    sizes: list[F64] = []
    exps: list[F64] = []
    yaws: list[float] = []
    xys: list[F64] = []
    prints: list[F64] = []
    for k in range(count):
        a, e = random_shape(rng, spec.box_fraction)
        yaw = float(rng.uniform(-np.pi, np.pi))
        shape = footprint(a, e, yaw)
        for _attempt in range(100):
            if k == 0:
                xy = np.zeros(2)
                break
            anchor = int(rng.integers(k))
            angle = rng.uniform(-np.pi, np.pi)
            u = np.array([math.cos(angle), math.sin(angle)])
            touch = contact_distance(prints[anchor], shape, u)
            if spec.penetration is None:
                xy = xys[anchor] + u * (touch + rng.uniform(*spec.gap))
            else:
                xy = xys[anchor] + u * (touch - rng.uniform(*spec.penetration))
            if _acceptable(xy, shape, xys, prints, anchor, spec):
                break
        else:
            return None
        sizes.append(a)
        exps.append(e)
        yaws.append(yaw)
        xys.append(xy)
        prints.append(shape)
    return np.array(sizes), np.array(exps), np.array(yaws), np.array(xys)


def _acceptable(
    xy: F64, shape: F64, xys: list[F64], prints: list[F64], anchor: int, spec: SceneSpec
) -> bool:
    for other, (centre, other_shape) in enumerate(zip(xys, prints, strict=True)):
        offset = xy - centre
        dist = float(np.linalg.norm(offset))
        if dist < 1e-9:
            return False
        overlap = contact_distance(other_shape, shape, offset / dist) - dist
        if spec.penetration is None:
            if overlap > -spec.gap[0]:
                return False
        elif other != anchor and overlap > spec.penetration[1]:
            return False
    return True


def random_scenes(
    num_scenes: int, spec: SceneSpec, seed: int, dtype: torch.dtype = torch.float32
) -> SceneBatch:
    """``num_scenes`` seeded random scenes as a padded :class:`SceneBatch`.

    Args:
        num_scenes: B.
        spec: object counts, penetration or gap, shapes, table height.
        seed: the seed; the same seed and spec give the same scenes.
        dtype: float dtype of the tensors.

    Returns:
        Scenes with N = ``spec.max_objects`` slots, centred on the origin in xy, objects
        resting on the table (z = table_z + a3), random yaw.
    """
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    rng = np.random.default_rng(seed)
    n = spec.max_objects
    sizes = np.full((num_scenes, n, 3), 0.01)
    exps = np.full((num_scenes, n, 2), 0.2)
    positions = np.zeros((num_scenes, n, 3))
    quats = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (num_scenes, n, 1))
    mask = np.zeros((num_scenes, n), dtype=bool)
    for s in range(num_scenes):
        count = int(rng.integers(spec.min_objects, spec.max_objects + 1))
        placed = None
        while placed is None:
            placed = _place_scene(rng, count, spec)
        a, e, yaw, xy = placed
        xy = xy - xy.mean(0)
        sizes[s, :count], exps[s, :count] = a, e
        positions[s, :count, :2] = xy
        positions[s, :count, 2] = spec.table_z + a[:, 2]
        quats[s, :count, 2], quats[s, :count, 3] = np.sin(yaw / 2), np.cos(yaw / 2)
        mask[s, :count] = True

    def t(x: F64) -> torch.Tensor:
        return torch.as_tensor(x, dtype=dtype)

    return SceneBatch(t(sizes), t(exps), t(positions), t(quats), torch.as_tensor(mask))


def tilted_scenes(scene: SceneBatch, tilt: float, seed: int) -> SceneBatch:
    """``scene`` with every object tilted by ``tilt`` radians about a random horizontal axis
    through its centre (as settled simulator poses and a robot's estimates are, by ~1e-5 to a
    few 1e-3 rad); positions, shapes and mask unchanged.

    Args:
        scene: B scenes, quaternions (x, y, z, w). tilt: radians. seed: the axes' seed.
    """
    rng = np.random.default_rng(seed)
    heading = torch.as_tensor(rng.uniform(0, 2 * math.pi, scene.mask.shape), dtype=scene.dtype)
    s, c = math.sin(tilt / 2), math.cos(tilt / 2)
    sx, sy = s * torch.cos(heading), s * torch.sin(heading)
    x, y, z, w = scene.quaternions.unbind(-1)
    # Hamilton product (sx, sy, 0, c) ⊗ q: the tilt applied after the object's rotation.
    quaternions = torch.stack(
        (c * x + sx * w + sy * z, c * y - sx * z + sy * w, c * z + sx * y - sy * x,
         c * w - sx * x - sy * y), dim=-1,
    )  # fmt: skip
    return scene.with_poses(scene.positions, quaternions)
