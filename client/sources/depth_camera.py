"""Depth camera → point cloud in the robot base frame: what a RealSense-style driver gives a robot.

A depth image (H, W) of z-depths along the optical axis (metres, or integer units times
``depth_scale``, e.g. 0.001 for a RealSense's uint16 millimetres; 0 / NaN / inf = no return),
pinhole intrinsics (pixels) and the camera-to-base transform (4 x 4, OpenCV camera axes: x
right, y down, z forward) give the cloud in the base frame, metres; then the workspace crop and
the table removal.

The intrinsics and extrinsics types of the simulator (:class:`sqpd.client.sim.camera.Intrinsics`
and ``Extrinsics``, same axes) plug in directly; this module does not import them (they pull in
mujoco). Pixel ``(u, v)`` is at ``(u + pixel_offset, v + pixel_offset)``: 0 for OpenCV /
RealSense intrinsics (integer pixel centres), 0.5 for the simulator's cameras.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sqpd.client.cloud_crop import crop_points
from sqpd.client.sources.base import Frame, as_cloud
from sqpd.client.table_plane import TablePlane, above_plane, fit_plane


class PinholeIntrinsics(Protocol):
    """Image size (px), focal lengths and principal point (px)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...


def transform_matrix(camera_to_base: Any) -> NDArray[np.float64]:
    """A (4, 4) camera-to-base transform from a 4 x 4 array or an object with ``matrix()``
    (the simulator's ``Extrinsics``)."""
    matrix = camera_to_base.matrix() if hasattr(camera_to_base, "matrix") else camera_to_base
    t = np.asarray(matrix, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"camera_to_base must be 4 x 4, got {t.shape}")
    return t


def depth_to_points(
    depth: ArrayLike,
    intrinsics: PinholeIntrinsics,
    camera_to_base: Any = None,
    *,
    depth_scale: float = 1.0,
    min_depth: float = 0.0,
    max_depth: float = np.inf,
    pixel_offset: float = 0.0,
) -> NDArray[np.float32]:
    """Back-project a depth image.

    Args:
        depth: (H, W) z-depths; times ``depth_scale`` gives metres.
        intrinsics: pinhole intrinsics matching the image size.
        camera_to_base: (4, 4) transform (or ``Extrinsics``); None: points stay in the camera
            frame (OpenCV axes).
        min_depth, max_depth: returns outside (min_depth, max_depth] metres are dropped.
        pixel_offset: 0 (integer pixel centres, OpenCV) or 0.5 (the simulator's cameras).

    Returns:
        (M, 3) float32 points, metres, in the base frame (the camera frame without a
        transform), one per valid pixel.
    """
    z = np.asarray(depth, dtype=np.float64) * depth_scale
    if z.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth image {z.shape} does not match the intrinsics "
            f"({intrinsics.height}, {intrinsics.width})"
        )
    valid = np.isfinite(z) & (z > min_depth) & (z <= max_depth)
    v, u = np.nonzero(valid)
    d = z[v, u]
    cam = np.stack(
        [
            (u + pixel_offset - intrinsics.cx) / intrinsics.fx * d,
            (v + pixel_offset - intrinsics.cy) / intrinsics.fy * d,
            d,
        ],
        axis=1,
    )
    if camera_to_base is not None:
        t = transform_matrix(camera_to_base)
        cam = cam @ t[:3, :3].T + t[:3, 3]
    return as_cloud(cam)


@dataclass
class DepthCamera:
    """A depth camera on a robot: each depth image becomes a cloud in the base frame, cropped
    to the workspace, with the table removed.

    Attributes:
        intrinsics: pinhole intrinsics (pixels).
        camera_to_base: (4, 4) camera-to-base transform (or the simulator's ``Extrinsics``).
        depth_scale: metres per depth unit (1.0 for float metres, 0.001 for uint16 mm).
        crop_min, crop_max: base-frame box kept, metres (None: no crop).
        table_z: table-top height in the base frame, metres; points below
            ``table_z + table_clearance`` are removed. None: the table is found by a RANSAC
            plane fit (:func:`sqpd.client.table_plane.fit_plane`, the service's too) and points
            within ``table_clearance`` of it or below it are removed.
        table_clearance: metres.
        remove_table: whether to remove the table at all.
        n_points: resample every cloud to this many points (None: keep all).
        pixel_offset: 0 for OpenCV / RealSense intrinsics, 0.5 for the simulator's cameras.
        max_depth: returns farther than this (metres) are dropped.
        seed: seeds the plane fit and the resampling.
        last_plane: the table plane of the last cloud (None before, or when none was fitted).
    """

    intrinsics: PinholeIntrinsics
    camera_to_base: Any
    depth_scale: float = 1.0
    crop_min: tuple[float, float, float] | None = None
    crop_max: tuple[float, float, float] | None = None
    table_z: float | None = None
    table_clearance: float = 0.005
    remove_table: bool = True
    n_points: int | None = None
    pixel_offset: float = 0.0
    max_depth: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.last_plane: TablePlane | None = None

    def cloud(self, depth: ArrayLike) -> NDArray[np.float32]:
        """The (N, 3) float32 base-frame cloud (metres) of one depth image (H, W)."""
        points = depth_to_points(
            depth, self.intrinsics, self.camera_to_base, depth_scale=self.depth_scale,
            max_depth=self.max_depth, pixel_offset=self.pixel_offset,
        )  # fmt: skip
        points = crop_points(points, self.crop_min, self.crop_max)
        if self.remove_table and len(points):
            if self.table_z is not None:
                points = points[points[:, 2] >= self.table_z + self.table_clearance]
            else:
                plane = fit_plane(points, self.table_clearance, seed=self.seed)
                self.last_plane = plane
                if plane is not None:
                    points = above_plane(points, plane, self.table_clearance)
        if self.n_points is not None and len(points):
            replace = len(points) < self.n_points
            idx = self._rng.choice(len(points), self.n_points, replace=replace)
            points = points[idx]
        return as_cloud(points)

    def frames(self, depths: Iterable[ArrayLike]) -> Iterator[Frame]:
        """A :class:`Frame` per depth image (no push, no truth)."""
        for i, depth in enumerate(depths):
            yield Frame(self.cloud(depth), frame_id="base", source=f"depth[{i}]")
