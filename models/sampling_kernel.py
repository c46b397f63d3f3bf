"""The surface samples of one superquadric (:func:`~sqpd.models.refinement.surface_samples`) as
compiled scalar code (numba), for the compiled surface stage.

The torch sampling (``refinement._object_samples``, the reference) takes ~2–3 ms per new shape
in small tensor operations; the service sees new predicted sizes on every request, so the
compiled surface stage samples its shapes here instead (~0.09 ms per shape of 4-object test
scenes at 2 mm, most of it the ray scales of step 2; kept in the compact form of
:func:`shape_grid`). The samples are the reference's, in its order, up to float
rounding (tests, float64):

1. a grid on every face of the box ``|x_k| ≤ a_k``: per axis ``2 ⌈a_k / spacing⌉ + 1`` values
   spread evenly over [−a_k, a_k] (borders and centre line included), faces in the order
   (axis k = 0, 1, 2) × (side −, +), each face cut into patches of PATCH × PATCH neighbours
   taken row by row, a patch's points row by row;
2. each grid point x projected along the ray from the centre onto the surface,
   ``x f(x)^(−e1/2)`` (``f`` of eq. 2.1.2, from per-axis powers: :func:`shape_grid`);
3. per patch: its centre (the mean of its samples), its radius (the distance from the centre to
   its farthest sample) and the box around its samples (centre and half-sizes).

Shapes: T samples, Q patches. Metres, the object's frame.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sqpd.models.depth_kernel import F64, I64, _jit
from sqpd.models.geometry import _COORD_EPS
from sqpd.models.refinement import PATCH


@_jit()
def _axis_values(half: float, spacing: float) -> F64:
    """``2 ⌈half / spacing⌉ + 1`` values from −half to half, evenly spaced (torch.linspace)."""
    n = 2 * math.ceil(half / spacing) + 1
    values = np.empty(n)
    step = 2 * half / (n - 1)
    for v in range(n):
        values[v] = -half + v * step if v < n // 2 else half - (n - 1 - v) * step
    return values


@_jit()
def _log_ratios(values: F64, half: float) -> F64:
    """log(max(|v|, ε)) − log(half) of every grid value v along an axis of half-length half."""
    out = np.empty(values.shape[0])
    for v in range(values.shape[0]):
        out[v] = math.log(max(abs(values[v]), _COORD_EPS)) - math.log(half)
    return out


@_jit()
def _powers(log_ratios: F64, power: float) -> F64:
    """exp(power · r) of every log ratio r = log(|v| / a) along an axis: |v / a|^power."""
    out = np.empty(log_ratios.shape[0])
    for v in range(log_ratios.shape[0]):
        out[v] = math.exp(power * log_ratios[v])
    return out


@_jit()
def _power(value: float, power: float) -> float:
    """value^power for value > 0 (exp and log, as the rest of the module computes)."""
    return math.exp(power * math.log(value))


@_jit()
def shape_grid(size: F64, exponents: F64, spacing: float) -> tuple[F64, I64, I64, F64]:
    """One superquadric's surface samples (see the module docstring) in compact form: what
    makes each sample (its grid values and ray scale), not the samples themselves, which
    :func:`sample_point` makes when they are needed. (A shape's ~15 000 samples at 2 mm take
    ~0.36 MB, and writing fresh memory costs page faults: ~0.2 ms per shape; this form takes
    ~1/8 of that.)

    Args:
        size: (3,) half-lengths a, metres. exponents: (2,) e1, e2. spacing: metres, > 0.

    Returns:
        grid: the axis values of axes 0, 1, 2 (metres), then per face axis k the ray scales of
        one quadrant of its grid (the same on both sides; a grid value and its mirror image are
        exact negatives); faces: (3, 6) per face axis k its grid's nu, nv, the offsets in
        ``grid`` of its u-axis values, v-axis values and quadrant scales, and the quadrant's
        row length; blocks: (Q, 3) per patch its face (2 k, + 1 on the + side), first row and
        first column; patches: (Q, 10) per patch its centre (3), its radius, its box's centre
        (3) and half-sizes (3), metres.
    """
    axes = [_axis_values(size[0], spacing), _axis_values(size[1], spacing),
            _axis_values(size[2], spacing)]  # fmt: skip
    counts = (axes[0].shape[0], axes[1].shape[0], axes[2].shape[0])
    faces = np.empty((3, 6), dtype=np.int64)
    total, patch_total = counts[0] + counts[1] + counts[2], 0
    for k in range(3):
        u_axis, v_axis = (1 if k == 0 else 0), (1 if k == 2 else 2)
        nu, nv = counts[u_axis], counts[v_axis]
        faces[k, 0], faces[k, 1] = nu, nv
        faces[k, 2] = 0 if u_axis == 0 else counts[0]
        faces[k, 3] = counts[0] + (0 if v_axis == 1 else counts[1])
        faces[k, 4], faces[k, 5] = total, nv // 2 + 1
        total += (nu // 2 + 1) * (nv // 2 + 1)
        patch_total += 2 * (-(-nu // PATCH)) * (-(-nv // PATCH))
    grid = np.empty(total)
    grid[: counts[0]] = axes[0]
    grid[counts[0] : counts[0] + counts[1]] = axes[1]
    grid[counts[0] + counts[1] : counts[0] + counts[1] + counts[2]] = axes[2]
    # f = (|x/a1|^(2/e2) + |y/a2|^(2/e2))^(e2/e1) + |z/a3|^(2/e1) from per-axis powers, then
    # the ray scale f^(−e1/2). On a face of axis k its own term is 1 (|±a_k / a_k| = 1), so
    # f ≥ 1: a term that underflows changes nothing, none overflows. (Eq. 2.1.2 in powers where
    # ``log_implicit_function`` works in logarithms: the same values up to rounding, with 2–4
    # exp/log calls per grid point instead of 3–6.)
    e1, e2 = float(exponents[0]), float(exponents[1])
    powers = [_powers(_log_ratios(axes[0], size[0]), 2.0 / e2),
              _powers(_log_ratios(axes[1], size[1]), 2.0 / e2),
              _powers(_log_ratios(axes[2], size[2]), 2.0 / e1)]  # fmt: skip
    for k in range(3):
        u_axis, v_axis = (1 if k == 0 else 0), (1 if k == 2 else 2)
        ratio = math.log(max(size[k], _COORD_EPS)) - math.log(size[k])  # of |±a_k|: 0
        own = math.exp((2.0 / e2 if k < 2 else 2.0 / e1) * ratio)
        at = faces[k, 4]
        for iu in range(faces[k, 0] // 2 + 1):
            # On the faces of axes 0 and 1 the (x, y) term is the row's (v is axis 2).
            row_xy = _power(own + powers[u_axis][iu], e2 / e1) if k < 2 else 0.0
            for iv in range(faces[k, 5]):
                if k < 2:
                    f = row_xy + powers[2][iv]
                else:
                    f = _power(powers[0][iu] + powers[1][iv], e2 / e1) + own
                grid[at] = _power(f, -0.5 * e1)
                at += 1
    blocks = np.empty((patch_total, 3), dtype=np.int64)
    patches = np.empty((patch_total, 10))
    buffer = np.empty((PATCH * PATCH, 3))
    q = 0
    for face in range(6):
        at = face_grid(faces, size, face)
        # The + face's samples are the − face's with axis k negated (the same scales times ±a_k),
        # in the same patches: its rows are the − face's, mirrored, bit for bit.
        mirror = (-(-at.nu // PATCH)) * (-(-at.nv // PATCH)) if face % 2 == 1 else 0
        for pu in range(0, at.nu, PATCH):
            for pv in range(0, at.nv, PATCH):
                blocks[q, 0], blocks[q, 1], blocks[q, 2] = face, pu, pv
                if mirror:
                    _mirror_patch(patches[q - mirror], at.axis, patches[q])
                else:
                    count = _patch_samples(grid, at, pu, pv, buffer)
                    _describe_patch(buffer[:count], patches[q])
                q += 1
    return grid, faces, blocks, patches


@_jit()
def _mirror_patch(row: F64, axis: int, out: F64) -> None:
    """Write into ``out`` the (10,) row of the mirror image through the plane x_axis = 0 of the
    patch described by ``row`` (its centres' coordinate ``axis`` negated)."""
    out[:] = row
    out[axis] = -row[axis]
    out[4 + axis] = -row[4 + axis]


class FaceGrid(NamedTuple):
    """What the samples of one face (2 k, + 1 on the + side) share in the compact form of
    :func:`shape_grid`: its axis k, grid sizes nu × nv, the offsets in ``grid`` of its u- and
    v-axis values and of its quadrant scales, the quadrant's row length and ±a_k (metres)."""

    axis: int
    nu: int
    nv: int
    u_values: int
    v_values: int
    scales: int
    stride: int
    side: float


@_jit()
def face_grid(faces: I64, size: F64, face: int) -> FaceGrid:
    """The :class:`FaceGrid` of a face of a shape of (3,) half-lengths ``size``."""
    k = face // 2
    row = faces[k]
    side = size[k] if face % 2 == 1 else -size[k]
    return FaceGrid(k, row[0], row[1], row[2], row[3], row[4], row[5], side)


@_jit()
def sample_point(grid: F64, at: FaceGrid, iu: int, iv: int) -> tuple[float, float, float]:
    """The sample at row iu, column iv of a face (:func:`face_grid`): its grid point (±a_k on
    axis k, the grid values on the other two, in ascending axis order) times the point's ray
    scale. Metres, the object's frame."""
    fu, fv = min(iu, at.nu - 1 - iu), min(iv, at.nv - 1 - iv)
    scale = grid[at.scales + fu * at.stride + fv]
    on_axis = at.side * scale
    u, v = grid[at.u_values + iu] * scale, grid[at.v_values + iv] * scale
    if at.axis == 0:
        return on_axis, u, v
    if at.axis == 1:
        return u, on_axis, v
    return u, v, on_axis


@_jit()
def _patch_samples(grid: F64, at: FaceGrid, pu: int, pv: int, out: F64) -> int:
    """Write the samples of the patch whose first row and column are pu, pv (row by row) into
    the first rows of ``out`` (room for them, 3); returns how many."""
    count = 0
    for iu in range(pu, min(pu + PATCH, at.nu)):
        for iv in range(pv, min(pv + PATCH, at.nv)):
            out[count, 0], out[count, 1], out[count, 2] = sample_point(grid, at, iu, iv)
            count += 1
    return count


@_jit()
def object_samples(size: F64, exponents: F64, spacing: float) -> tuple[F64, I64, F64]:
    """One superquadric's surface samples written out (see the module docstring; a test hook:
    the surface stage keeps the compact form of :func:`shape_grid`).

    Returns:
        points (T, 3) in the object's frame, grouped by patch; bounds (Q + 1,): patch q holds
        samples bounds[q] … bounds[q + 1] − 1; patches (Q, 10) as :func:`shape_grid` has them.
    """
    grid, faces, blocks, patches = shape_grid(size, exponents, spacing)
    q_total = blocks.shape[0]
    total = 2 * (faces[0, 0] * faces[0, 1] + faces[1, 0] * faces[1, 1] + faces[2, 0] * faces[2, 1])
    points = np.empty((total, 3))
    bounds = np.empty(q_total + 1, dtype=np.int64)
    s = 0
    for q in range(q_total):
        bounds[q] = s
        at = face_grid(faces, size, blocks[q, 0])
        s += _patch_samples(grid, at, blocks[q, 1], blocks[q, 2], points[s:])
    bounds[q_total] = s
    return points, bounds, patches


@_jit()
def _describe_patch(points: F64, row: F64) -> None:
    """Write the (10,) row of a patch of (K, 3) samples: centre, radius, box centre, box
    half-sizes (see :func:`shape_grid`)."""
    count = points.shape[0]
    # The three axes in one pass (their sums in the samples' order), so that they overlap.
    x0, y0, z0 = points[0, 0], points[0, 1], points[0, 2]
    sx = sy = sz = 0.0
    low_x, low_y, low_z, high_x, high_y, high_z = x0, y0, z0, x0, y0, z0
    for p in range(count):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        sx, sy, sz = sx + x, sy + y, sz + z
        low_x, low_y, low_z = min(low_x, x), min(low_y, y), min(low_z, z)
        high_x, high_y, high_z = max(high_x, x), max(high_y, y), max(high_z, z)
    row[0], row[1], row[2] = sx / count, sy / count, sz / count
    row[4], row[5], row[6] = (low_x + high_x) / 2, (low_y + high_y) / 2, (low_z + high_z) / 2
    row[7], row[8], row[9] = (high_x - low_x) / 2, (high_y - low_y) / 2, (high_z - low_z) / 2
    # The largest squared distance, then its root: √ is monotonic and correctly rounded, so
    # this is the largest distance.
    farthest = 0.0
    for p in range(count):
        dx, dy, dz = points[p, 0] - row[0], points[p, 1] - row[1], points[p, 2] - row[2]
        farthest = max(farthest, dx * dx + dy * dy + dz * dz)
    row[3] = math.sqrt(farthest)
