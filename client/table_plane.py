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
#: :func:`find_table` fits the plane on a seeded subsample of at most this many points.
FIT_POINTS = 4096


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

    Returns:
        The plane, refined by least squares on the inliers (points within ``threshold``
        metres), normal pointing +z; None with fewer than 3 points or no plane within
        ``max_tilt_deg`` of horizontal.
    """
    if len(points) < 3:
        return None
    rng = np.random.default_rng(seed)
    p = np.asarray(points, dtype=np.float64)
    best: NDArray[np.bool_] | None = None
    min_nz = np.cos(np.deg2rad(max_tilt_deg))
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        if abs(n[2]) < min_nz:
            continue
        inliers = np.abs((p - a) @ n) < threshold
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None:
        return None
    q = p[best]
    centre = q.mean(axis=0)
    normal = np.linalg.svd(q - centre, full_matrices=False)[2][-1]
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
    sample = points
    if len(points) > FIT_POINTS:
        sample = points[np.random.default_rng(seed).choice(len(points), FIT_POINTS, replace=False)]
    plane = fit_plane(sample, clearance, seed=seed)
    if plane is None:
        return None
    heights = plane.heights(points)
    share = float(np.mean(np.abs(heights) < clearance))
    if share < min_share or np.mean(heights < -clearance) > TABLE_MAX_BELOW:
        return None
    if np.sum(heights > clearance) < min_left:
        return None
    return TablePlane(plane.normal, plane.offset, share)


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
