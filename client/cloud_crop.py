"""The workspace crop of a point cloud: the points inside an axis-aligned box of the base frame.
One implementation for the SDK's ``DepthCamera`` and the service's R path (a request's
``point_cloud.crop``); numpy only. Units: metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


def inside_box(
    points: NDArray[np.float32], lo: Sequence[float] | None, hi: Sequence[float] | None
) -> NDArray[np.bool_]:
    """(N,) whether each of the (N, 3) points lies in the box [lo, hi] (metres, bounds
    included; None: unbounded on that side)."""
    keep = np.ones(len(points), dtype=bool)
    if lo is not None:
        keep &= np.all(points >= np.asarray(lo, dtype=np.float64), axis=1)
    if hi is not None:
        keep &= np.all(points <= np.asarray(hi, dtype=np.float64), axis=1)
    return keep


def crop_points(
    points: NDArray[np.float32], lo: Sequence[float] | None, hi: Sequence[float] | None
) -> NDArray[np.float32]:
    """The (M, 3) points of ``points`` inside the box [lo, hi] (see :func:`inside_box`)."""
    if lo is None and hi is None:
        return points
    return points[inside_box(points, lo, hi)]


__all__ = ["crop_points", "inside_box"]
