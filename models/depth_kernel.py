"""The compiled arithmetic the kernels share: the depth δ_p of one point inside a superquadric and
its gradient, and the numba decorator they are compiled with.

One implementation for the voxel loop (:mod:`~sqpd.models.repulsion_kernel`, a column of voxels
at a time), the measurement (:mod:`~sqpd.models.measure_kernel`) and the surface stage
(:mod:`~sqpd.models.refinement_kernel`, single samples): the arithmetic of
``columns.voxel_depths`` and ``columns.voxel_depth_gradient`` (those of
``geometry.normalized_distance`` and ``radial_distance``) operation by operation, split into

- :func:`planar_logs` and :func:`planar_terms`: what depends on (q_x, q_y) only, computed once per
  column of voxels;
- :func:`voxel_log_f`: ``log f`` at a height q_z (the inside test);
- :func:`inside_depth`: δ_p of a point inside (``log f < 0``) and the intermediates of its
  gradient; :func:`depth_gradient`: ∂δ_p/∂q from them;
- :func:`point_depth`: the three in a row for one point.

q is the point in the penetrated object's frame, metres; an object's shape constants are its
(10,) row of ``columns._shape_table``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple, TypeVar, cast

import numba
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.columns import _A, _HALF_E1, _LOG_A, _RATIO, _TWO_E1, _TWO_E2
from sqpd.models.configs import Distance
from sqpd.models.geometry import _COORD_EPS

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Flags = NDArray[np.bool_]

_F = TypeVar("_F", bound=Callable[..., Any])


def _jit(parallel: bool = False) -> Callable[[_F], _F]:
    """``numba.njit(cache=True, nogil=True)``, typed so that mypy keeps the decorated function's
    signature. ``nogil``: a kernel releases the GIL while it runs, so that the service's event
    loop (probes, other requests' parsing) goes on while the model worker computes."""
    # A numba Dispatcher is called like the function it compiles.
    return cast(Callable[[_F], _F], numba.njit(cache=True, parallel=parallel, nogil=True))


@_jit()
def _logaddexp(a: float, b: float) -> float:
    """log(eᵃ + eᵇ), as torch.logaddexp computes it."""
    if math.isinf(a) and a == b:
        return a
    return max(a, b) + math.log1p(math.exp(-abs(a - b)))


@_jit()
def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


@_jit()
def column_base(
    ri: F64, rj: F64, ti: F64, tj: F64, x: float, y: float
) -> tuple[float, float, float]:
    """The base ``T_j⁻¹ T_i (x, y, 0)`` (metres, j's frame) of i's column at (x, y) (metres,
    i's frame), with the arithmetic of ``penetration._column_segments``; ri, rj (3, 3) and
    ti, tj (3,) are the poses of i and j."""
    w0 = ri[0, 0] * x + ri[0, 1] * y + ti[0] - tj[0]
    w1 = ri[1, 0] * x + ri[1, 1] * y + ti[1] - tj[1]
    w2 = ri[2, 0] * x + ri[2, 1] * y + ti[2] - tj[2]
    qx = rj[0, 0] * w0 + rj[1, 0] * w1 + rj[2, 0] * w2
    qy = rj[0, 1] * w0 + rj[1, 1] * w1 + rj[2, 1] * w2
    base_z = rj[0, 2] * w0 + rj[1, 2] * w1 + rj[2, 2] * w2
    return qx, qy, base_z


class PlanarTerms(NamedTuple):
    """The terms of δ_p at q = (q_x, q_y, ·) that do not depend on q_z (:func:`planar_terms`).

    Attributes:
        qx, qy: the point's x and y in the penetrated object's frame, metres.
        cx, cy: max(|q_x|, ε), max(|q_y|, ε). sx, sy: (2/e2) log(c_x,y / a_1,2).
        term_xy: (e2/e1) log(e^sx + e^sy), as torch's logsumexp computes it.
        soft_x, soft_y: the softmax of (sx, sy). square_xy: c_x² + c_y².
        box_xy: min(a1 − |q_x|, a2 − |q_y|), metres. t0, t1: d|q_x,y|/dq where the clamp
            passes it (sign, else 0).
    """

    qx: float
    qy: float
    cx: float
    cy: float
    sx: float
    sy: float
    term_xy: float
    soft_x: float
    soft_y: float
    square_xy: float
    box_xy: float
    t0: float
    t1: float


class InsideDepth(NamedTuple):
    """δ_p of a point inside (:func:`inside_depth`) and the intermediates of its gradient.

    Attributes:
        depth: δ_p, metres (0 on the surface). norm: ‖c‖, c = max(|q|, ε). surface: the surface
            radius ‖c‖/F. radial: δ_s = ‖c‖ − ‖c‖/F. weight: the logaddexp weight w of the
            (x, y) term. g0, g1, g2: ĝ = ∇_c log F. box: max(min_k (a_k − |q_k|), 0).
            cosine: cos φ = 1/(‖c‖ ‖ĝ‖).
    """

    depth: float
    norm: float
    surface: float
    radial: float
    weight: float
    g0: float
    g1: float
    g2: float
    box: float
    cosine: float


@_jit()
def planar_logs(qx: float, qy: float, shape: F64) -> tuple[float, float, float, float]:
    """c_x = max(|q_x|, ε), c_y and s_x = (2/e2) log(c_x / a1), s_y at (q_x, q_y) for an object
    of (10,) shape constants."""
    two_e2 = shape[_TWO_E2]
    cx, cy = max(abs(qx), _COORD_EPS), max(abs(qy), _COORD_EPS)
    sx = two_e2 * (math.log(cx) - shape[_LOG_A])
    sy = two_e2 * (math.log(cy) - shape[_LOG_A + 1])
    return cx, cy, sx, sy


@_jit()
def planar_terms(
    qx: float, qy: float, logs: tuple[float, float, float, float], shape: F64
) -> PlanarTerms:
    """The q_z-free terms of δ_p at (q_x, q_y), with ``logs`` = :func:`planar_logs` there, for
    an object of (10,) shape constants: those of ``columns.voxel_depths``, in its order."""
    cx, cy, sx, sy = logs
    # top = max(sx, sy) and e^(s − top), with exp(0) = 1 exactly not called for.
    if sx >= sy:
        top, ex, ey = sx, 1.0, math.exp(sy - sx)
    else:
        top, ex, ey = sy, math.exp(sx - sy), 1.0
    term_xy = shape[_RATIO] * (math.log(ex + ey) + top)
    soft_x, soft_y = ex / (ex + ey), ey / (ex + ey)
    square_xy = cx * cx + cy * cy
    box_xy = min(shape[_A] - abs(qx), shape[_A + 1] - abs(qy))
    t0 = _sign(qx) if cx > _COORD_EPS else 0.0  # d|q|/dq where the clamp passes it
    t1 = _sign(qy) if cy > _COORD_EPS else 0.0
    return PlanarTerms(
        qx, qy, cx, cy, sx, sy, term_xy, soft_x, soft_y, square_xy, box_xy, t0, t1
    )  # fmt: skip


@_jit()
def voxel_log_f(qz: float, term_xy: float, shape: F64) -> tuple[float, float, float]:
    """``c_z = max(|q_z|, ε)``, ``(2/e1) log(c_z/a3)`` and ``log f`` at height q_z (metres) of a
    column with ``T_xy`` (:attr:`PlanarTerms.term_xy`); (10,) shape constants."""
    cz = max(abs(qz), _COORD_EPS)
    term_z = shape[_TWO_E1] * (math.log(cz) - shape[_LOG_A + 2])
    return cz, term_z, _logaddexp(term_xy, term_z)


@_jit()
def inside_depth(
    xy: PlanarTerms,
    qz: float,
    cz: float,
    term_z: float,
    log_f: float,
    shape: F64,
    normalized: bool,
) -> InsideDepth:
    """δ_p of a point inside (``log f < 0``) at (xy.qx, xy.qy, qz), with c_z, its term and
    ``log f`` from :func:`voxel_log_f`, and the intermediates of its gradient."""
    square = xy.square_xy + cz * cz
    norm = math.sqrt(square)
    surface = math.exp(0.5 * math.log(square) - shape[_HALF_E1] * log_f)
    radial = norm - surface
    weight = 1.0 / (1.0 + math.exp(-(xy.term_xy - term_z)))
    g0, g1, g2 = weight * xy.soft_x / xy.cx, weight * xy.soft_y / xy.cy, (1.0 - weight) / cz
    box = max(min(xy.box_xy, shape[_A + 2] - abs(qz)), 0.0)
    cosine = 1.0 / (norm * math.sqrt(g0 * g0 + g1 * g1 + g2 * g2))
    depth = min(max(-(radial * cosine), 0.0), box) if normalized else max(-radial, 0.0)
    return InsideDepth(depth, norm, surface, radial, weight, g0, g1, g2, box, cosine)


@_jit()
def depth_gradient(
    xy: PlanarTerms, qz: float, cz: float, inside: InsideDepth, shape: F64, normalized: bool
) -> tuple[float, float, float]:
    """∂δ_p/∂q at a point inside with δ_p > 0 (``columns.voxel_depth_gradient``)."""
    two_e1 = shape[_TWO_E1]
    cx, cy = xy.cx, xy.cy
    norm, surface, radial = inside.norm, inside.surface, inside.radial
    g0, g1, g2 = inside.g0, inside.g1, inside.g2
    t0, t1 = xy.t0, xy.t1
    t2 = _sign(qz) if cz > _COORD_EPS else 0.0
    # ∂δ_s/∂c = c/N (1 − 1/F) + (N/F) ĝ; surface = N/F.
    ratio_s = 1 - surface / norm
    dr0 = cx / norm * ratio_s + surface * g0
    dr1 = cy / norm * ratio_s + surface * g1
    dr2 = cz / norm * ratio_s + surface * g2
    if not normalized:
        return -t0 * dr0, -t1 * dr1, -t2 * dr2
    # ∂(δ_s cos φ)/∂c, cos φ = 1/(N ‖ĝ‖); h = ∂(‖ĝ‖²/2)/∂ log c.
    weight, soft_x, soft_y, cosine = inside.weight, xy.soft_x, xy.soft_y, inside.cosine
    gg0, gg1, gg2 = g0 * g0, g1 * g1, g2 * g2
    k1 = two_e1 * ((1 - weight) * (gg0 + gg1) - weight * gg2)
    k2 = shape[_TWO_E2] * (gg0 * soft_y - gg1 * soft_x)
    h0, h1, h2 = k1 * soft_x + k2 - gg0, k1 * soft_y + -k2 - gg1, -k1 - gg2
    gsum, nn = gg0 + gg1 + gg2, norm * norm
    gx = -t0 * (cosine * (dr0 - radial * (cx / nn + h0 / (gsum * cx))))
    gy = -t1 * (cosine * (dr1 - radial * (cy / nn + h1 / (gsum * cy))))
    gz = -t2 * (cosine * (dr2 - radial * (cz / nn + h2 / (gsum * cz))))
    estimate = radial * cosine
    if estimate <= -inside.box:
        # The box cap is the depth: −sign(q_k) on its minimal axes, ties split as autograd
        # splits them (evenly; half to the estimate on a tie).
        share = 0.5 if estimate == -inside.box else 0.0
        l0, l1, l2 = shape[_A] - abs(xy.qx), shape[_A + 1] - abs(xy.qy), shape[_A + 2] - abs(qz)
        low = min(l0, l1, l2)
        e0 = 1.0 if l0 == low else 0.0
        e1 = 1.0 if l1 == low else 0.0
        e2 = 1.0 if l2 == low else 0.0
        ties = e0 + e1 + e2
        gx = share * gx + (1 - share) * (-_sign(xy.qx) * e0 / ties)
        gy = share * gy + (1 - share) * (-_sign(xy.qy) * e1 / ties)
        gz = share * gz + (1 - share) * (-_sign(qz) * e2 / ties)
    return gx, gy, gz


@_jit()
def point_depth(
    xy: PlanarTerms, qz: float, shape: F64, normalized: bool
) -> tuple[float, float, float, float]:
    """δ_p at q = (xy.qx, xy.qy, qz) (metres, the object's frame) and ∂δ_p/∂q: returns
    (δ_p, ∂δ_p/∂q_x, ∂/∂q_y, ∂/∂q_z), all 0 where δ_p is 0 (outside, ``log f ≥ 0``, or on the
    surface)."""
    cz, term_z, log_f = voxel_log_f(qz, xy.term_xy, shape)
    if not log_f < 0:
        return 0.0, 0.0, 0.0, 0.0  # outside: δ_p = 0, no gradient
    inside = inside_depth(xy, qz, cz, term_z, log_f, shape, normalized)
    if not inside.depth > 0:
        return 0.0, 0.0, 0.0, 0.0
    gx, gy, gz = depth_gradient(xy, qz, cz, inside, shape, normalized)
    return inside.depth, gx, gy, gz


@_jit()
def _point_depths(points: F64, shape: F64, normalized: bool, out: F64) -> None:
    """:func:`point_depth` of (E, 3) points in objects of (E, 10) shape constants, into (E, 4)
    rows (δ_p, ∂δ_p/∂q): a test hook."""
    for e in range(points.shape[0]):
        q, constants = points[e], shape[e]
        xy = planar_terms(q[0], q[1], planar_logs(q[0], q[1], constants), constants)
        out[e, 0], out[e, 1], out[e, 2], out[e, 3] = point_depth(xy, q[2], constants, normalized)


def point_depths(points: Tensor, shape: Tensor, distance: Distance = "normalized") -> Tensor:
    """(E, 4) δ_p and ∂δ_p/∂q of (E, 3) points (metres, each in its object's frame) in objects
    of (E, 10) shape constants (``columns._shape_table``), by :func:`point_depth`: what
    ``columns.voxel_depths`` and ``columns.voxel_depth_gradient`` give (a test hook)."""
    out = np.empty((points.shape[0], 4))
    _point_depths(
        np.ascontiguousarray(points.detach().to(torch.float64).numpy()),
        np.ascontiguousarray(shape.detach().to(torch.float64).numpy()),
        distance == "normalized",
        out,
    )
    return torch.from_numpy(out)
