"""The common frame type of the point-cloud sources."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sqpd.client.schema import Push


def as_cloud(points: ArrayLike) -> NDArray[np.float32]:
    """``points`` as a C-contiguous (N, 3) float32 array (metres); non-finite rows dropped.

    Raises:
        ValueError: when the array is not (N, 3).
    """
    array = np.asarray(points, dtype=np.float32)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {array.shape}")
    finite = np.isfinite(array).all(axis=1)
    return np.ascontiguousarray(array if finite.all() else array[finite])


@dataclass(frozen=True)
class Frame:
    """One observation of a source.

    Attributes:
        points: (N, 3) float32, metres, robot base frame (``frame_id`` when a recording had no
            transform to the base given).
        push: the push executed after the observation, when known (metres, base frame).
        truth: ground truth when known (e.g. ``positions`` (K, 3) metres, ``quaternions``
            (K, 4) x, y, z, w, ``sizes`` (K, 3) half-lengths, ``exponents`` (K, 2); recordings
            pass on whatever arrays they hold besides the cloud and the push).
        stamp_ns: acquisition time, nanoseconds (ROS time for recordings), when known.
        frame_id: the frame the points are in.
        source: where the frame came from (file name, topic or key).
    """

    points: NDArray[np.float32]
    push: Push | None = None
    truth: dict[str, Any] = field(default_factory=dict)
    stamp_ns: int | None = None
    frame_id: str = "base"
    source: str = ""
