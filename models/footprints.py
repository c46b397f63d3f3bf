"""Upright footprints: how well one rectangle or circle explains a set of points seen from above,
and the straight cut that splits them into two explained parts.

Objects of the pushing world stand upright, so seen from above each is a rectangle (a box) or a
disc (a cylinder); two of them in contact are convex and so always separable by a straight line.
Used by :mod:`sqpd.models.contact` on the top faces of touching objects of the same height,
whose points form one plane. Units: metres (the costs have none).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

#: Cut directions tried by :func:`best_cut`, evenly over 180°, and the cut positions, as
#: fractions of the points along each direction; the best is then refined once, on a grid of
#: half the steps around it.
CUT_ANGLES = 8
CUT_FRACTIONS: NDArray[np.float64] = np.linspace(0.1, 0.9, 17)


def footprint_cost(xy: NDArray[np.float64]) -> float:
    """1 − (area of the points' convex hull) / (area of the smallest of: the minimum-area
    rectangle around the hull, the circle fitted to the hull's corners grown to hold them all).

    0 when a rectangle or disc fits the hull exactly, larger the less it does (an L-shaped or
    waisted union of two footprints). Degenerate sets (under 4 points, collinear) cost 0.
    """
    if len(xy) < 4:
        return 0.0
    try:
        hull = ConvexHull(xy)
    except QhullError:
        return 0.0
    corners, area = xy[hull.vertices], float(hull.volume)
    if area <= 0.0:
        return 0.0
    edges = np.roll(corners, -1, axis=0) - corners
    angle = np.arctan2(edges[:, 1], edges[:, 0])
    c, s = np.cos(angle), np.sin(angle)
    along, across = corners @ np.stack([c, s]), corners @ np.stack([-s, c])  # (V, E)
    rectangle = float(((np.ptp(along, 0)) * np.ptp(across, 0)).min())
    # Kåsa's algebraic circle fit: |p|² = 2 p·c + (r² − |c|²), least squares (normal equations).
    system = np.column_stack([2.0 * corners, np.ones(len(corners))])
    try:
        centre = np.linalg.solve(system.T @ system, system.T @ (corners**2).sum(1))[:2]
    except np.linalg.LinAlgError:
        centre = corners.mean(0)
    radius = float(np.sqrt(((corners - centre) ** 2).sum(1).max()))
    return 1.0 - area / min(rectangle, np.pi * radius**2)


def _cuts(
    xy: NDArray[np.float64], min_points: int, angles: NDArray[np.float64],
    fractions: NDArray[np.float64],
) -> tuple[float, float, float, NDArray[np.bool_] | None]:  # fmt: skip
    """The best of the cuts at ``angles`` × ``fractions``: (cost, angle, fraction, side)."""
    best: tuple[float, float, float, NDArray[np.bool_] | None] = (np.inf, 0.0, 0.0, None)
    n = len(xy)
    for angle in angles:
        along = xy @ np.array([np.cos(angle), np.sin(angle)])
        order = np.sort(along)
        for fraction in fractions:
            k = int(fraction * n)
            if k < min_points or n - k < min_points:
                continue
            side = along <= order[k - 1]
            cost = max(footprint_cost(xy[side]), footprint_cost(xy[~side]))
            if cost < best[0]:
                best = (cost, float(angle), float(fraction), side)
    return best


def best_cut(xy: NDArray[np.float64], min_points: int) -> tuple[float, NDArray[np.bool_] | None]:
    """The straight cut of ``xy`` (N, 2) whose worse part costs least (:func:`footprint_cost`):
    that cost and the (N,) side of each point, or (inf, None) when no cut leaves both parts
    ``min_points`` points. Coarse (:data:`CUT_ANGLES` × :data:`CUT_FRACTIONS`), then refined."""
    angle_step = np.pi / CUT_ANGLES
    fraction_step = float(CUT_FRACTIONS[1] - CUT_FRACTIONS[0])
    angles = np.arange(CUT_ANGLES, dtype=np.float64) * angle_step
    coarse = _cuts(xy, min_points, angles, CUT_FRACTIONS)
    if coarse[3] is None:
        return np.inf, None
    halves = np.array([-0.5, 0.0, 0.5])
    fine = _cuts(
        xy, min_points, coarse[1] + halves * angle_step, coarse[2] + halves * fraction_step
    )
    cost, _, _, side = min(coarse, fine, key=lambda cut: cut[0])
    return cost, side


def split_footprints(
    xy: NDArray[np.float64], min_points: int, explained: float, ratio: float, depth: int = 4
) -> NDArray[np.int64]:
    """Labels 0 … S−1 of ``xy`` (N, 2): cut in two, recursively (at most ``depth`` times),
    while the set costs at least ``explained`` and the best cut leaves two parts that both
    cost at most ``ratio`` × the whole: two footprints explain it much better than one.

    Relative, not absolute: one object's top, partly hidden or sparsely sampled, often costs
    0.1–0.2 and so does any cut of it, while two touching tops of one height (two discs side
    by side cost only 0.11) fall to under half their cost when cut between them."""
    labels = np.zeros(len(xy), dtype=np.int64)
    if depth <= 0 or len(xy) < 2 * min_points:
        return labels
    whole = footprint_cost(xy)
    if whole < explained:
        return labels
    cost, side = best_cut(xy, min_points)
    if side is None or cost > ratio * whole:
        return labels
    first = 0
    for part in (np.flatnonzero(side), np.flatnonzero(~side)):
        sub = split_footprints(xy[part], min_points, explained, ratio, depth - 1)
        labels[part] = sub + first
        first += int(sub.max()) + 1
    return labels
