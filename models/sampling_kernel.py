"""The surface samples of one superquadric (:func:`~sqpd.models.refinement.surface_samples`) as
compiled scalar code (numba), for the compiled surface stage.

The torch sampling (``refinement._object_samples``, the reference) takes ~2–3 ms per new shape
in small tensor operations; the service sees new predicted sizes on every request, so the
compiled surface stage samples its shapes here instead (~0.05 ms per shape). The samples are the
reference's, in its order, up to float rounding (tests, float64):

1. a grid on every face of the box ``|x_k| ≤ a_k``: per axis ``2 ⌈a_k / spacing⌉ + 1`` values
   spread evenly over [−a_k, a_k] (borders and centre line included), faces in the order
   (axis k = 0, 1, 2) × (side −, +), each face cut into patches of PATCH × PATCH neighbours
   taken row by row, a patch's points row by row;
2. each grid point x projected along the ray from the centre onto the surface,
   ``x f(x)^(−e1/2)`` (``f`` of eq. 2.1.2, evaluated in logarithms as
   :func:`~sqpd.models.geometry.log_implicit_function` does);
3. per patch: its centre (the mean of its samples), its radius (the distance from the centre to
   its farthest sample) and the box around its samples (centre and half-sizes).

Shapes: T samples, Q patches. Metres, the object's frame.
"""

from __future__ import annotations

import math

import numpy as np

from sqpd.models.depth_kernel import F64, I64, _jit, _logaddexp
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
def _ray_scale(log_ratio: tuple[float, float, float], exponents: F64) -> float:
    """f(x)^(−e1/2) at a point with log(|x_k| / a_k) = log_ratio (``log_implicit_function``'s
    arithmetic): the point times it lies on the surface."""
    e1, e2 = exponents[0], exponents[1]
    sx, sy = (2.0 / e2) * log_ratio[0], (2.0 / e2) * log_ratio[1]
    top = max(sx, sy)  # logsumexp as torch computes it
    log_xy = math.log(math.exp(sx - top) + math.exp(sy - top)) + top
    log_f = _logaddexp((e2 / e1) * log_xy, (2.0 / e1) * log_ratio[2])
    return math.exp(-0.5 * e1 * log_f)


@_jit()
def object_samples(size: F64, exponents: F64, spacing: float) -> tuple[F64, I64, F64]:
    """One superquadric's surface samples (see the module docstring).

    Args:
        size: (3,) half-lengths a, metres. exponents: (2,) e1, e2. spacing: metres, > 0.

    Returns:
        points (T, 3) in the object's frame, grouped by patch; bounds (Q + 1,): patch q holds
        samples bounds[q] … bounds[q + 1] − 1; patches (Q, 10): per patch its centre (3), its
        radius, its box's centre (3) and half-sizes (3), metres.
    """
    axes = [_axis_values(size[0], spacing), _axis_values(size[1], spacing),
            _axis_values(size[2], spacing)]  # fmt: skip
    logs = [_log_ratios(axes[0], size[0]), _log_ratios(axes[1], size[1]),
            _log_ratios(axes[2], size[2])]  # fmt: skip
    total, patch_total = 0, 0
    for k in range(3):
        nu, nv = axes[1 if k == 0 else 0].shape[0], axes[1 if k == 2 else 2].shape[0]
        total += 2 * nu * nv
        patch_total += 2 * (-(-nu // PATCH)) * (-(-nv // PATCH))
    points = np.empty((total, 3))
    bounds = np.empty(patch_total + 1, dtype=np.int64)
    patches = np.empty((patch_total, 10))
    s, q = 0, 0
    for k in range(3):
        u_axis = 1 if k == 0 else 0  # the other two axes, in ascending order
        v_axis = 1 if k == 2 else 2
        us, vs = axes[u_axis], axes[v_axis]
        nu, nv = us.shape[0], vs.shape[0]
        # The scale of grid point (iu, iv), the same on both sides: |x| alone enters it, and
        # the grid is symmetric (value v and n − 1 − v are exact negatives), so one quadrant is
        # computed and mirrored.
        log_ratio = np.empty(3)
        log_ratio[k] = math.log(max(size[k], _COORD_EPS)) - math.log(size[k])  # of |±a_k|
        scales = np.empty((nu, nv))
        for iu in range(nu // 2 + 1):
            log_ratio[u_axis] = logs[u_axis][iu]
            for iv in range(nv // 2 + 1):
                log_ratio[v_axis] = logs[v_axis][iv]
                scale = _ray_scale((log_ratio[0], log_ratio[1], log_ratio[2]), exponents)
                scales[iu, iv] = scales[nu - 1 - iu, iv] = scale
                scales[iu, nv - 1 - iv] = scales[nu - 1 - iu, nv - 1 - iv] = scale
        for side in (-1.0, 1.0):
            for pu in range(0, nu, PATCH):
                for pv in range(0, nv, PATCH):
                    bounds[q] = s
                    for iu in range(pu, min(pu + PATCH, nu)):
                        for iv in range(pv, min(pv + PATCH, nv)):
                            scale = scales[iu, iv]
                            point = points[s]
                            point[k] = side * size[k] * scale
                            point[u_axis], point[v_axis] = us[iu] * scale, vs[iv] * scale
                            s += 1
                    _describe_patch(points[bounds[q] : s], patches[q])
                    q += 1
    bounds[q] = s
    return points, bounds, patches


@_jit()
def _describe_patch(points: F64, row: F64) -> None:
    """Write the (10,) row of a patch of (K, 3) samples: centre, radius, box centre, box
    half-sizes (see :func:`object_samples`)."""
    count = points.shape[0]
    for k in range(3):
        total, low, high = 0.0, points[0, k], points[0, k]
        for p in range(count):
            total += points[p, k]
            low, high = min(low, points[p, k]), max(high, points[p, k])
        row[k] = total / count
        row[4 + k], row[7 + k] = (low + high) / 2, (high - low) / 2
    reach = 0.0
    for p in range(count):
        dx, dy, dz = points[p, 0] - row[0], points[p, 1] - row[1], points[p, 2] - row[2]
        reach = max(reach, math.sqrt(dx * dx + dy * dy + dz * dz))
    row[3] = reach
