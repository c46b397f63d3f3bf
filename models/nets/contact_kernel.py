"""The contact features of :mod:`sqpd.models.nets.dynamics_contact` as compiled scalar code
(numba), for inference.

The torch implementation (``dynamics_contact.contact_features``, the reference, and the one
training uses) takes ~450 small tensor operations per call, about a third of a GT prediction's
network time; here the same arithmetic runs as float64 loops over (ego, column, outline point),
in the reference's order, so that in float64 the two agree up to the rounding of the
transcendentals (tests). Inputs of another dtype are computed in float64 and returned in theirs.

Shapes: E egos, M columns, K = :data:`~sqpd.models.nets.dynamics_contact.OUTLINE_POINTS`
outline samples; metres, ego frame.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from sqpd.models.depth_kernel import F64, _jit, _logaddexp
from sqpd.models.nets.dynamics_contact import (
    CLEARANCE_LIMIT,
    CONTACT_DIM,
    NO_REACH,
    OUTLINE_POINTS,
    PUSHER_RADIUS,
    REACH_RANGE,
)

_THETA = np.arange(OUTLINE_POINTS, dtype=np.float64) * (2.0 * math.pi / OUTLINE_POINTS)
_COS, _SIN = np.cos(_THETA), np.sin(_THETA)
#: log max(|cos θ_k|, 1e-12) and of |sin θ_k|: the outline's radii need no logarithm per point.
_LOG_COS = np.log(np.maximum(np.abs(_COS), 1e-12))
_LOG_SIN = np.log(np.maximum(np.abs(_SIN), 1e-12))
#: Up to this many columns (E · M) a call takes the compiled features; larger batches the
#: torch ones (not measured beyond). Measured on one thread of CPU time, compiled vs torch, two
#: runs on a shared machine: 4 × 4 columns 0.07–0.10 vs 0.39–0.60 ms, 32 × 4 0.55–0.76 vs
#: 0.87–1.27, 128 × 4 2.2–3.0 vs 2.3–3.9, 256 × 4 4.6–6.2 vs 7.5–8.4, 512 × 4 9.5–11.1 vs
#: 13.0–14.6 (the radii once per footprint and no sort per pair made the compiled ones faster
#: at every size; 128 before them).
MAX_COMPILED_COLUMNS = 2048


@_jit()
def _radius(cos: float, sin: float, a1: float, a2: float, e2: float) -> float:
    """``dynamics_contact._radius`` of one direction."""
    power = 2.0 / e2
    log_x = power * math.log(max(abs(cos), 1e-12) / a1)
    log_y = power * math.log(max(abs(sin), 1e-12) / a2)
    return math.exp(-0.5 * e2 * _logaddexp(log_x, log_y))


@_jit()
def _radial_distance(px: float, py: float, pose: F64) -> float:
    """``dynamics_contact._radial_distance`` of one point to the footprint ``pose`` (7,):
    centre x, y, cos and sin of the yaw, a1, a2, e2."""
    rx, ry = px - pose[0], py - pose[1]
    c, s = pose[2], pose[3]
    local_x = c * rx + s * ry
    local_y = c * ry - s * rx
    length = max(math.hypot(local_x, local_y), 1e-9)
    return length - _radius(local_x / length, local_y / length, pose[4], pose[5], pose[6])


@_jit()
def _nearest(points: F64, pose: F64, lower: F64) -> tuple[float, int]:
    """The smallest :func:`_radial_distance` of ``points`` (K, 2) to the footprint ``pose`` and
    the first point that has it (``torch.min``'s choice among equals).

    A point's distance is at least its distance from the centre less the footprint's largest
    radius, √(a1² + a2²) (``lower``, scratch (K,)): the point with the smallest bound is tried
    first, then only the points whose bound does not exceed the best distance so far, which
    changes neither the value nor the point (a point skipped is farther than the best)."""
    k_count = points.shape[0]
    reach = math.sqrt(pose[4] * pose[4] + pose[5] * pose[5])
    first = 0
    for k in range(k_count):
        lower[k] = math.hypot(points[k, 0] - pose[0], points[k, 1] - pose[1]) - reach
        if lower[k] < lower[first]:
            first = k
    best, index = _radial_distance(points[first, 0], points[first, 1], pose), first
    for k in range(k_count):
        if k == first or lower[k] > best:
            continue
        here = _radial_distance(points[k, 0], points[k, 1], pose)
        if here < best or (here == best and k < index):
            best, index = here, k
    return best, index


@_jit()
def _features(x: F64, a: F64, out: F64) -> None:
    """Fill ``out`` (E, M, 7) from ``x`` (E, 13, M) and ``a`` (E, 5)."""
    cos, sin, log_cos, log_sin = _COS, _SIN, _LOG_COS, _LOG_SIN
    e_count, m_count = x.shape[0], x.shape[2]
    k_count = cos.shape[0]
    poses = np.empty((m_count, 7))
    outline = np.empty((m_count, k_count, 2))
    along = np.empty(k_count)
    lateral = np.empty(k_count)
    lower = np.empty(k_count)
    # The outline's radii depend on the footprint (a1, a2, e2) only, which each object has in
    # every ego's columns: computed once per distinct footprint of the call.
    shapes = np.empty((e_count * m_count, 3))
    radii = np.empty((e_count * m_count, k_count))
    known = 0
    for e in range(e_count):
        for m in range(m_count):
            pose = poses[m]
            pose[0], pose[1] = x[e, 1, m], x[e, 2, m]
            yaw = 2.0 * math.atan2(x[e, 6, m], x[e, 7, m])
            pose[2], pose[3] = math.cos(yaw), math.sin(yaw)
            pose[4], pose[5] = max(x[e, 8, m], 1e-4), max(x[e, 9, m], 1e-4)
            pose[6] = min(max(x[e, 12, m], 0.05), 2.0)
            c, s = pose[2], pose[3]
            found = -1
            for index in range(known):
                if (shapes[index, 0] == pose[4] and shapes[index, 1] == pose[5]
                        and shapes[index, 2] == pose[6]):  # fmt: skip
                    found = index
                    break
            if found < 0:
                found, known = known, known + 1
                shapes[found, 0], shapes[found, 1], shapes[found, 2] = pose[4], pose[5], pose[6]
                power, log_a1, log_a2 = 2.0 / pose[6], math.log(pose[4]), math.log(pose[5])
                for k in range(k_count):
                    # _radius(cos[k], sin[k], …) with the logarithms of cos and sin tabulated.
                    log_x, log_y = power * (log_cos[k] - log_a1), power * (log_sin[k] - log_a2)
                    radii[found, k] = math.exp(-0.5 * pose[6] * _logaddexp(log_x, log_y))
            for k in range(k_count):
                r = radii[found, k]
                outline[m, k, 0] = pose[0] + r * (c * cos[k] - s * sin[k])
                outline[m, k, 1] = pose[1] + r * (s * cos[k] + c * sin[k])
        start_x, start_y, push_x, push_y = a[e, 0], a[e, 1], a[e, 3], a[e, 4]
        for m in range(m_count):
            row = out[e, m]
            # The other's points against the ego (d1), the ego's against the other (d2).
            d1, i1 = _nearest(outline[m], poses[0], lower)
            d2, i2 = _nearest(outline[0], poses[m], lower)
            gap = max(min(d1, d2), 0.0)
            ox, oy = outline[m, i1, 0], outline[m, i1, 1]
            if d1 <= d2:  # the radial foot of the other's point on the ego's outline
                scale = 1.0 - d1 / max(math.sqrt(ox * ox + oy * oy), 1e-9)
                cx, cy = ox * scale, oy * scale
            else:
                cx, cy = outline[0, i2, 0], outline[0, i2, 1]
            norm = max(math.sqrt(cx * cx + cy * cy), 1e-9)
            row[0], row[1], row[2], row[3], row[4] = gap, cx / norm, cy / norm, cx, cy

            for k in range(k_count):
                rx, ry = outline[m, k, 0] - start_x, outline[m, k, 1] - start_y
                along[k] = rx * push_x + ry * push_y
                lateral[k] = rx * push_y - ry * push_x
            reach = NO_REACH
            crossing = False
            high, low, nearest = -math.inf, math.inf, math.inf
            for k in range(k_count):
                v0, u0 = lateral[k], along[k]
                nxt = (k + 1) % k_count
                v1, u1 = lateral[nxt], along[nxt]
                if abs(v0) <= PUSHER_RADIUS:
                    meet = u0 - math.sqrt(max(PUSHER_RADIUS**2 - v0 * v0, 0.0))
                    reach = min(reach, meet)
                if v0 * v1 <= 0:
                    crossing = True
                    share = v0 / (1.0 if v0 == v1 else v0 - v1)
                    reach = min(reach, u0 + (u1 - u0) * share - PUSHER_RADIUS)
                high, low = max(high, v0), min(low, v0)
                nearest = min(nearest, abs(v0))
            row[5] = min(max(reach, REACH_RANGE[0]), REACH_RANGE[1])
            inside = min(high, -low)
            clearance = (-inside if crossing else nearest) - PUSHER_RADIUS
            row[6] = min(max(clearance, -CLEARANCE_LIMIT), CLEARANCE_LIMIT)

            # Zero: the ego's pair rows (0–4) of column 0, padded columns, anything not finite.
            real = x[e, 0, m] > 0
            for f in range(CONTACT_DIM):
                if not (real and math.isfinite(row[f])) or (m == 0 and f < 5):
                    row[f] = 0.0


def compiled_contact_features(x: Tensor, a: Tensor) -> Tensor:
    """:func:`~sqpd.models.nets.dynamics_contact.contact_features`, compiled (no autograd).

    Args:
        x: (E, 13, M) encoded scene features per ego (column 0 = the ego), CPU.
        a: (E, 5) encoded push per ego: start (x, y, height), (cos, sin) of the direction.

    Returns:
        (E, M, 7) features per column in ``x``'s dtype, metres (lengths) and unit vectors,
        ego frame.
    """
    e, _, m = x.shape
    x64 = np.ascontiguousarray(x.detach().to(torch.float64).numpy())
    a64 = np.ascontiguousarray(a.detach().to(torch.float64).numpy())
    out = np.empty((e, m, CONTACT_DIM))
    _features(x64, a64, out)
    return torch.from_numpy(out).to(x.dtype)
