"""The table under the objects: a RANSAC fit of the dominant horizontal plane of a cloud, and
its removal. One implementation for the SDK's :class:`~sqpd.client.sources.depth_camera.
DepthCamera` and the service's R path (``sqpd.service.table_height``); numpy only, no torch.

Frames and units: (N, 3) points in the robot base frame (z up), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: Points within this distance of the plane (metres) count as the table.
TABLE_CLEARANCE = 0.005
#: A plane is taken for the table when it holds at least this share of a cloud's points ...
TABLE_MIN_SHARE = 0.5
#: ... and at most this share of the points lies deeper than the clearance below it (a table is
#: the lowest surface; a box's top face has its sides below it).
TABLE_MAX_BELOW = 0.02
#: :func:`fit_plane` scores its candidate planes on a seeded subsample of at most this many
#: points.
FIT_POINTS = 2048


@dataclass(frozen=True)
class TablePlane:
    """A plane ``normal · p + offset = 0`` (metres), ``normal`` (3,) a unit vector pointing up.

    Attributes:
        normal: (3,) unit normal, z > 0.
        offset: metres.
        share: the share of the fitted cloud's points on the plane (within the clearance).
    """

    normal: NDArray[np.float64]
    offset: float
    share: float

    def heights(self, points: NDArray[np.float32]) -> NDArray[np.float64]:
        """(N,) signed height of each of the (N, 3) points above the plane, metres."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def z_at(self, x: float, y: float) -> float:
        """The plane's height z at (x, y), metres."""
        n = self.normal
        return float(-(self.offset + n[0] * x + n[1] * y) / n[2])


def fit_plane(
    points: NDArray[np.float32],
    threshold: float = TABLE_CLEARANCE,
    iterations: int = 200,
    max_tilt_deg: float = 20.0,
    seed: int = 0,
) -> TablePlane | None:
    """RANSAC fit of the dominant roughly horizontal plane (the table) of (N, 3) points.

    ``iterations`` candidate planes through three points each are scored at once on a seeded
    subsample of at most :data:`FIT_POINTS` points; the best is refined by least squares on
    its inliers among all the points (within ``threshold`` metres).

    Returns:
        The plane, normal pointing +z; None with fewer than 3 points or no candidate within
        ``max_tilt_deg`` of horizontal.
    """
    if len(points) < 3:
        return None
    rng = np.random.default_rng(seed)
    p = np.asarray(points, dtype=np.float64)
    sample = p if len(p) <= FIT_POINTS else p[rng.choice(len(p), FIT_POINTS, replace=False)]
    a, b, c = sample[rng.integers(0, len(sample), size=(iterations, 3))].transpose(1, 0, 2)
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    valid = norms > 1e-12
    normals = normals[valid] / norms[valid, None]
    a = a[valid]
    level = np.abs(normals[:, 2]) >= np.cos(np.deg2rad(max_tilt_deg))
    normals, a = normals[level], a[level]
    if len(normals) == 0:
        return None
    offsets = -(normals * a).sum(axis=1)  # (C,)
    scores = (np.abs(sample @ normals.T + offsets) < threshold).sum(axis=0)
    best = int(np.argmax(scores))
    inliers = p[np.abs(p @ normals[best] + offsets[best]) < threshold]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    if normal[2] < 0:
        normal = -normal
    offset = float(-normal @ centre)
    share = float(np.mean(np.abs(p @ normal + offset) < threshold))
    return TablePlane(normal, offset, share)


def above_plane(
    points: NDArray[np.float32], plane: TablePlane, clearance: float = TABLE_CLEARANCE
) -> NDArray[np.float32]:
    """The (M, 3) points higher than ``clearance`` metres above ``plane`` (the table and
    everything below it removed)."""
    return points[plane.heights(points) > clearance]


def find_table(
    points: NDArray[np.float32],
    clearance: float = TABLE_CLEARANCE,
    min_share: float = TABLE_MIN_SHARE,
    min_left: int = 1,
    seed: int = 0,
) -> TablePlane | None:
    """The table plane of a cloud that contains one, or None (a cloud of the objects alone).

    A fitted plane is the table when it holds at least ``min_share`` of the points, at most
    :data:`TABLE_MAX_BELOW` of them lie deeper than ``clearance`` below it, and at least
    ``min_left`` points lie above it (a cloud that is all plane is left alone: it may be one
    object's top face).
    """
    plane = fit_plane(points, clearance, seed=seed)
    if plane is None or plane.share < min_share:
        return None
    heights = plane.heights(points)
    if np.mean(heights < -clearance) > TABLE_MAX_BELOW or np.sum(heights > clearance) < min_left:
        return None
    return plane


__all__ = [
    "FIT_POINTS",
    "TABLE_CLEARANCE",
    "TABLE_MAX_BELOW",
    "TABLE_MIN_SHARE",
    "TablePlane",
    "above_plane",
    "find_table",
    "fit_plane",
]
