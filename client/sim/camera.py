"""Ray-cast depth cameras: labelled point clouds without a GPU (``mujoco.mj_multiRay``).

Frames: intrinsics follow the pinhole model in pixels; a camera's extrinsics give the
camera-to-world transform with OpenCV axes (x right, y down, z forward). Points come out in the
world frame (robot base frame), metres. Labels: 0 = table, i + 1 = object i; anything else
(the floor) is dropped, and the pusher (geom group 3) is invisible.

Only rays that can reach the crop box are cast (a slab test done once per camera) and, with
table removal on, only the full-resolution rays near objects found by a coarse pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.world import TABLE_TOP, WORKSPACE_MAX, WORKSPACE_MIN, Physics


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics: image size (px), focal lengths and principal point (px)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view (deg)."""
        f = width / 2.0 / np.tan(np.deg2rad(hfov_deg) / 2.0)
        return cls(width, height, float(f), float(f), width / 2.0, height / 2.0)

    def matrix(self) -> NDArray[np.float64]:
        """K (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Extrinsics:
    """Camera pose in the world: position (3,) m and camera-to-world rotation (3 x 3, row-major)."""

    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]

    @classmethod
    def look(
        cls,
        position: tuple[float, float, float],
        forward: tuple[float, float, float],
        up: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Extrinsics:
        """Camera at ``position``, optical axis along ``forward``, image "up" towards ``up``."""
        z = np.asarray(forward, dtype=np.float64)
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rot = np.column_stack([x, y, z])
        rows = tuple((float(r[0]), float(r[1]), float(r[2])) for r in rot)
        return cls((float(position[0]), float(position[1]), float(position[2])), rows)

    def matrix(self) -> NDArray[np.float64]:
        """Camera-to-world transform T (4, 4)."""
        t = np.eye(4)
        t[:3, :3] = np.array(self.rotation)
        t[:3, 3] = self.position
        return t


@dataclass(frozen=True)
class Camera:
    """One depth camera."""

    intrinsics: Intrinsics
    extrinsics: Extrinsics
    name: str = "main"


def official_camera(width: int = 640, height: int = 480) -> Camera:
    """The official fixed camera: at (−0.030, 0.0155, 0.777) looking along (0.650, −0.003, −0.760),
    about 49° below the horizontal, 75° horizontal field of view."""
    return Camera(
        Intrinsics.from_hfov(width, height, 75.0),
        Extrinsics.look((-0.030, 0.0155, 0.777), (0.650, -0.003, -0.760)),
    )


@dataclass(frozen=True)
class CloudConfig:
    """How a raw scan becomes a cloud.

    Attributes:
        n_points: fixed point count after resampling.
        crop_min, crop_max: world-frame box (m) kept; x, y are the official workspace, z reaches
            0.5 so that the 20 cm objects keep their tops (the official 0.435 cuts them).
        table_clearance: points lower than table top + this (m) are removed as table.
        remove_table: whether to remove them.
        depth_noise_std: Gaussian noise on each ray's depth (m).
        dropout: probability that a ray returns nothing.
    """

    n_points: int = 2048
    crop_min: tuple[float, float, float] = (WORKSPACE_MIN[0], WORKSPACE_MIN[1], TABLE_TOP - 0.001)
    crop_max: tuple[float, float, float] = (WORKSPACE_MAX[0], WORKSPACE_MAX[1], 0.5)
    table_clearance: float = 0.002
    remove_table: bool = True
    depth_noise_std: float = 0.0
    dropout: float = 0.0


def _pixel_rays(camera: Camera, step: int) -> NDArray[np.float64]:
    """World directions (H // step, W // step, 3) through the centres of step x step pixel blocks,
    scaled so that their camera-frame z is 1 (so a ray's parameter is the z-depth)."""
    k, ext = camera.intrinsics, camera.extrinsics
    u = np.arange(k.width // step) * step + step / 2.0
    v = np.arange(k.height // step) * step + step / 2.0
    uu, vv = np.meshgrid(u, v)
    cam = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu)], axis=-1)
    out: NDArray[np.float64] = cam @ np.array(ext.rotation).T
    return out


def _reaches_box(
    origin: NDArray[np.float64],
    vec: NDArray[np.float64],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """Slab test: which rays (..., 3) from ``origin`` pass through the box [lo, hi]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo - origin) / vec
        t1 = (hi - origin) / vec
    tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
    out: NDArray[np.bool_] = (tmax >= np.maximum(tmin, 0.0)) & np.isfinite(tmax)
    return out


class _CameraRays:
    """Precomputed rays of one camera: the full-resolution rays that can reach the crop box, and
    a coarse grid (one ray per ``COARSE`` x ``COARSE`` block) used to find the objects first."""

    COARSE = 4

    def __init__(self, camera: Camera, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> None:
        c = self.COARSE
        k = camera.intrinsics
        self.origin = np.array(camera.extrinsics.position, dtype=np.float64)
        hc, wc = k.height // c, k.width // c
        fine = _pixel_rays(camera, 1)[: hc * c, : wc * c]
        fine_ok = _reaches_box(self.origin, fine, lo, hi)
        # Pixels grouped by block: (hc, c, wc, c) -> (hc * wc, c * c).
        blocks = np.arange(hc * c * wc * c).reshape(hc, c, wc, c).transpose(0, 2, 1, 3)
        self.block_pixels = blocks.reshape(hc * wc, c * c)
        self.fine_vec = np.ascontiguousarray(fine.reshape(-1, 3))
        self.fine_ok = fine_ok.reshape(-1)
        self.fine_roi = np.flatnonzero(self.fine_ok)
        coarse = _pixel_rays(camera, c)
        self.coarse_shape = (hc, wc)
        self.coarse_roi = np.flatnonzero(fine_ok.reshape(hc, c, wc, c).any(axis=(1, 3)))
        self.coarse_vec = np.ascontiguousarray(coarse.reshape(-1, 3)[self.coarse_roi])


def _cast(
    physics: Physics,
    origin: NDArray[np.float64],
    vec: NDArray[np.float64],
    groups: NDArray[np.uint8],
) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
    """mj_multiRay over rays (M, 3): hit geom ids (M,) (−1 = miss) and depths (M,)."""
    n = len(vec)
    geomid = np.zeros(n, dtype=np.int32)
    dist = np.zeros(n, dtype=np.float64)
    if n:
        flat = np.ascontiguousarray(vec).reshape(-1)
        mujoco.mj_multiRay(
            physics.model, physics.data, origin, flat, groups, 1, -1, geomid, dist, None, n, 10.0
        )
    return geomid, dist


class RayCamera:
    """Casts the rays of one or more cameras into a Physics and returns a labelled cloud.

    With table removal on, a coarse pass (one ray per 4 x 4 pixels) finds the objects and only
    the full-resolution rays of the blocks around object hits are cast: the same points as a
    full-resolution scan, for a fraction of the rays. With table removal off every
    full-resolution ray that can reach the crop box is cast.
    """

    def __init__(self, cameras: list[Camera], cfg: CloudConfig) -> None:
        self.cameras = cameras
        self.cfg = cfg
        lo, hi = np.array(cfg.crop_min), np.array(cfg.crop_max)
        self._rays = [_CameraRays(c, lo, hi) for c in cameras]
        self._groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)
        self.last_ray_count = 0

    def _fine_pixels(
        self, physics: Physics, rays: _CameraRays, label_of: NDArray[np.int16]
    ) -> NDArray[np.int64]:
        if not self.cfg.remove_table:
            return rays.fine_roi
        gid, _ = _cast(physics, rays.origin, rays.coarse_vec, self._groups)
        hc, wc = rays.coarse_shape
        hit = np.zeros(hc * wc, dtype=bool)
        hit[rays.coarse_roi] = label_of[gid] >= 1
        grid = hit.reshape(hc, wc)
        grown = grid.copy()
        grown[1:] |= grid[:-1]
        grown[:-1] |= grid[1:]
        g2 = grown.copy()
        g2[:, 1:] |= grown[:, :-1]
        g2[:, :-1] |= grown[:, 1:]
        pix = rays.block_pixels[np.flatnonzero(g2.reshape(-1))].reshape(-1)
        return pix[rays.fine_ok[pix]]

    def scan(
        self, physics: Physics, rng: np.random.Generator
    ) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
        """Raw cloud: points (M, 3) world m and labels (M,), after noise, dropout, crop and
        table removal (no resampling)."""
        mujoco.mj_kinematics(physics.model, physics.data)
        label_of = np.full(physics.model.ngeom + 1, -1, dtype=np.int16)
        label_of[physics.table_geom] = 0
        label_of[physics.object_geoms] = np.arange(1, len(physics.object_geoms) + 1)
        pts, labels = [], []
        cfg = self.cfg
        self.last_ray_count = 0
        for rays in self._rays:
            pix = np.sort(self._fine_pixels(physics, rays, label_of))
            vec = rays.fine_vec[pix]
            gid, depth = _cast(physics, rays.origin, vec, self._groups)
            self.last_ray_count += len(pix)
            lab = label_of[gid]  # a miss (−1) indexes the extra −1 entry
            keep = lab >= 0
            if cfg.dropout > 0.0:
                keep &= rng.random(len(pix)) >= cfg.dropout
            if cfg.depth_noise_std > 0.0:
                depth = depth + rng.normal(0.0, cfg.depth_noise_std, size=len(pix))
            idx = np.flatnonzero(keep)
            pts.append(rays.origin + vec[idx] * depth[idx, None])
            labels.append(lab[idx])
        points = np.concatenate(pts)
        label = np.concatenate(labels)
        lo, hi = np.array(cfg.crop_min), np.array(cfg.crop_max)
        inside = np.all((points >= lo) & (points <= hi), axis=1)
        if cfg.remove_table:
            inside &= points[:, 2] >= TABLE_TOP + cfg.table_clearance
        return points[inside], label[inside]


def resample(
    points: NDArray[np.float64], labels: NDArray[np.int16], count: int, rng: np.random.Generator
) -> tuple[NDArray[np.float64], NDArray[np.int16]]:
    """Exactly ``count`` points: a random subset without replacement when there are enough,
    otherwise every point once plus random repeats. Never creates a point that was not scanned.

    Raises:
        ValueError: when there are no points at all.
    """
    n = len(points)
    if n == 0:
        raise ValueError("empty cloud: nothing to resample")
    if n >= count:
        idx = rng.choice(n, size=count, replace=False)
    else:
        idx = np.concatenate([rng.permutation(n), rng.integers(0, n, size=count - n)])
    return points[idx], labels[idx]
