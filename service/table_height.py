"""The table-top height an answer uses, and the warnings when the request's disagrees with its
scene.

A request's ``table_z`` is used when given, else the service's setting (``SQPD_TABLE_Z``), else
it is inferred: on the GT path from the objects' lowest points (objects rest on the table), on
the R path from the cloud's table plane when the cloud holds one
(:func:`sqpd.client.table_plane.find_table`, the SDK's ``DepthCamera`` fit; its points are then
removed before segmentation), else from the cloud's lowest points. An inferred height comes
with the warning ``table_z_inferred``; a given one that the objects (or the cloud) float above
or sink below by more than :data:`TABLE_TOLERANCE` with ``objects_above_table`` /
``objects_below_table``. Every warning is logged too.

Frames and units: the request's frame (z up), metres; quaternions (x, y, z, w).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sqpd.client.schema import AnswerWarning, SceneObject
from sqpd.client.table_plane import above_plane, find_table

log = logging.getLogger(__name__)

#: How far the objects' (or the cloud's) lowest points may lie from a given table top, metres,
#: before the answer warns: resting objects touch it, and the clean camera clouds of the
#: simulator reach within 2.5 mm of it (max over 200 test scenes).
TABLE_TOLERANCE = 0.02
#: The cloud's "lowest points": this quantile of its heights (robust to a few stray points).
LOW_QUANTILE = 0.005
#: A table plane is removed only when at least this many points (one object's worth, the R
#: path's ``min_points``) lie above it.
MIN_OBJECT_POINTS = 50


@dataclass(frozen=True)
class TableChoice:
    """The table of one request's answer.

    Attributes:
        table_z: the table-top height used, metres.
        warnings: what the answer should say about it.
        points: R path: the (M, 3) float32 cloud to segment (its table plane removed when it
            had one); None on the GT path.
    """

    table_z: float
    warnings: tuple[AnswerWarning, ...] = ()
    points: NDArray[np.float32] | None = None


def lowest_points(objects: Sequence[SceneObject]) -> list[float]:
    """Each object's lowest height, metres: the lowest corner of its bounding box (exact for an
    object standing on a face, as objects on a table do)."""
    out = []
    for obj in objects:
        x, y, z, w = obj.pose.orientation
        # the world-z row of the rotation matrix: how far each body axis reaches down
        row = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
        reach = sum(abs(r) * a for r, a in zip(row, obj.shape.size, strict=True))
        out.append(obj.pose.position[2] - reach)
    return out


def _warn(code: str, message: str) -> AnswerWarning:
    (log.info if code == "table_z_inferred" else log.warning)("%s: %s", code, message)
    return AnswerWarning(code=code, message=message)


def _decide(measured: float, given: float | None, what: str) -> tuple[float, list[AnswerWarning]]:
    """The table height and the warnings, from ``measured`` (the height of ``what``) and the
    ``given`` one."""
    if given is None:
        measured = round(measured, 6)  # micrometres: no float noise in the answer
        return measured, [
            _warn(
                "table_z_inferred",
                f"no table_z given: the table top was inferred at {measured:.4f} m from {what} "
                "(give table_z, metres, to set it)",
            )
        ]
    gap = measured - given
    if gap > TABLE_TOLERANCE:
        code, where = "objects_above_table", "below"
    elif gap < -TABLE_TOLERANCE:
        code, where = "objects_below_table", "above"
    else:
        return given, []
    message = (
        f"table_z = {given:.4f} m lies {abs(gap):.4f} m {where} {what} ({measured:.4f} m; "
        f"tolerance {TABLE_TOLERANCE} m): is table_z the table-top height in the request's "
        "frame?"
    )
    return given, [_warn(code, message)]


def for_objects(objects: Sequence[SceneObject], given: float | None) -> TableChoice:
    """The table of a GT-path request (``given``: its table_z or the setting, or None)."""
    table_z, warnings = _decide(min(lowest_points(objects)), given, "the objects' lowest points")
    return TableChoice(table_z, tuple(warnings))


def for_cloud(points: NDArray[np.float32], given: float | None, seed: int = 0) -> TableChoice:
    """The table of an R-path request's (N, 3) cloud (``given`` as :func:`for_objects`), and
    the cloud without its table plane."""
    plane = find_table(points, min_left=MIN_OBJECT_POINTS, seed=seed)
    if plane is None:
        measured = float(np.quantile(points[:, 2].astype(np.float64), LOW_QUANTILE))
        kept, what = points, "the cloud's lowest points"
    else:
        kept = above_plane(points, plane)
        centre = kept[:, :2].astype(np.float64).mean(axis=0)
        measured, what = plane.z_at(float(centre[0]), float(centre[1])), "the cloud's table plane"
    table_z, warnings = _decide(measured, given, what)
    return TableChoice(table_z, tuple(warnings), kept)


__all__ = ["TABLE_TOLERANCE", "TableChoice", "for_cloud", "for_objects", "lowest_points"]
