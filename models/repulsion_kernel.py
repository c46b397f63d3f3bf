"""The repulsion loop of :func:`~sqpd.models.repulsion.repulse` as compiled scalar code (numba).

The analytic torch path (``repulsion._repulse_analytic``) spends its time dispatching some 1 500
small tensor operations per scene, not computing. For scenes whose objects are all upright
(z-axis ±e_z, :func:`~sqpd.models.columns.upright_objects`) this module runs the same loop as
float64 scalar loops compiled by numba: the same culls, voxels, depths, gradients and steps in the
same order, so the result is the torch path's up to float rounding (~1e-16 m in float64).

The maths (thesis §3.2, Algorithm 1). Object i (half-lengths a, exponents e1, e2) has the voxel
columns of :func:`~sqpd.models.geometry.voxel_columns`: column (ix, iy) of its 2h_x × 2h_y grid is
centred at ``x = (ix − h_x + 1/2) d``, ``y = (iy − h_y + 1/2) d`` and holds the 2n voxels
``z = (k − n + 1/2) d``, 0 ≤ k < 2n, with ``n = ⌊a3 (1 − g^(e2/e1))^(e1/2) / d + 1/2⌋``,
``g = |x/a1|^(2/e2) + |y/a2|^(2/e2)``. Seen from j, a voxel x of i is
``q = R_jᵀ (R_i x + t_i − t_j)`` and contributes ``δ_p(q) d³`` to the potential
``V = Σ_i Σ_{j≠i} Σ_k δ_p(q_ik) d³``: inside j (``log f(q) < 0``) δ_p is the normalised depth
``min(max(0, −δ_s cos φ), min_k (a_k − |q_k|))`` or the radial depth ``max(0, −δ_s)``
(``RepulsionConfig.distance``), outside it is 0. A step moves every object of a scene that is not
yet separated by ``t_xy ← t_xy − clip((1 + β) ε ∇_t V)``, ``θ ← θ − clip((1 − β) ε ∇_θ V)``
(``clip``: scale down to the step cap), with ∂δ_p/∂q of
:func:`~sqpd.models.columns.voxel_depth_gradient` turned into ∂/∂(x, y, θ) as
:func:`~sqpd.models.columns.planar_gradient` does, until the scene's deepest voxel depth is at
most its tolerance or ``max_iterations`` steps were taken. (This is the voxel stage of
:func:`~sqpd.models.repulsion.repulse`; a surface stage may follow it there.)

The loop of one scene (scenes are independent, so a batch runs in parallel over scenes)::

    lay out the columns (n of every column) of the scene's objects
    for step in 0 … max_iterations:
        R_m = R_z(θ_m) R0_m, t_m = t0_m + (x_m, y_m, 0) for every object m
        for every ordered pair (i, j), i ≠ j, with ‖t_i − t_j‖ < ‖a_i‖ + ‖a_j‖:
            for every column of i centred in the bounding rectangle (in i's frame) of j's
                    inflated footprint (the cull of columns.upright_candidates):
                cut the column to the z-interval inside j's inflated shape at its (x, y)
                for every voxel q of the cut: δ_p(q), and where δ_p > 0, g = ∂δ_p/∂q
            Σ (g, q × g) over the pair's voxels → the pair's ∂/∂(x, y, θ) of i and of j
        deepest = max δ_p; stop if deepest ≤ tolerance_b (converged) or step = max_iterations
        take every object's capped step; iterations += 1

The arithmetic mirrors the torch code it replaces (``columns.upright_candidates``,
``candidate_points``, ``voxel_depths``, ``voxel_depth_gradient``, ``planar_gradient``,
``geometry._column_layout``, ``repulsion._LoopState``) operation by operation, so the two differ
only where libm and torch round a transcendental differently. The per-column terms of δ_p that
depend on q_x, q_y alone are computed once per column, not per voxel; the per-voxel depth is
:func:`~sqpd.models.depth_kernel.point_depth`, shared with the measurement and the surface
stage.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np
import torch
from torch import Tensor

# A module import, not `from … import`: repulsion.py may import this module while it is itself
# being imported; the names are looked up only when a function runs.
import sqpd.models.repulsion_loop as _repulsion
from sqpd.models.columns import (
    _A,
    _CULL_SLACK,
    _HALF_E1,
    _LOG_A,
    _RATIO,
    _TWO_E1,
    _TWO_E2,
    ColumnObjects,
)
from sqpd.models.configs import UPRIGHT_SNAP, Distance
from sqpd.models.depth_kernel import (
    F64,
    I64,
    Flags,
    _jit,
    _logaddexp,
    column_base,
    planar_logs,
    planar_terms,
    point_depth,
)
from sqpd.models.geometry import ColumnGrid
from sqpd.models.scene import SceneBatch

if TYPE_CHECKING:
    from sqpd.models.configs import RepulsionConfig
    from sqpd.models.repulsion_loop import RepulsionResult

#: From this many scenes on (and with more than one numba thread) a batch runs in parallel over
#: scenes; smaller ones take the serial variant, which has no thread launch to pay.
PARALLEL_MIN_SCENES = 16


class _Objects(NamedTuple):
    """The M real objects of B scenes of N slots, packed in slot order, with C columns in all.

    Attributes:
        object_of: (B, N) packed object of each slot, −1 for padding.
        sizes: (M, 3) half-lengths a, metres. exponents: (M, 2) e1, e2.
        frame0: (M, 3, 3) input rotations. origin0: (M, 3) input positions, metres.
        radius: (M,) bounding-sphere radii ‖a‖, metres.
        shape: (M, 10) a, log a, 2/e1, 2/e2, e2/e1, e1/2 (``columns._shape_table``).
        reach: (M, 3) half-lengths inflated by the cull slack, metres.
        half: (M, 2) (h_x, h_y) of the column grid. first: (M,) first column of each object.
        layers: (C,) n of every column (0: the column misses the shape); the kernel fills it.
    """

    object_of: I64
    sizes: F64
    exponents: F64
    frame0: F64
    origin0: F64
    radius: F64
    shape: F64
    reach: F64
    half: I64
    first: I64
    layers: I64


class _Settings(NamedTuple):
    """The loop's settings: d (metres), the depth measure, each scene's tolerance (B,) (metres),
    d³, the step rates (1 ± β) ε, the translation and yaw caps (≤ 0 for none), the iteration
    cap and the stop flag (a (1,) bool array another thread may set: the loop then ends before
    its next iteration, :mod:`sqpd.models.deadline`)."""

    voxel_size: float
    normalized: bool
    tolerance: F64
    volume: float
    rate_xy: float
    rate_yaw: float
    cap_xy: float
    cap_yaw: float
    max_iterations: int
    stop: Flags


class _Loop(NamedTuple):
    """What the loop writes. Scratch: frame (M, 3, 3), origin (M, 3) the current poses and
    gradient (M, 3) Σ ∂δ_p/∂(x, y, θ). Results: xy (M, 2) and yaw (M,) offsets (metres,
    radians), and per scene (B,) iterations, converged, depth and initial_depth (metres)."""

    frame: F64
    origin: F64
    gradient: F64
    xy: F64
    yaw: F64
    iterations: I64
    converged: Flags
    depth: F64
    initial_depth: F64


@_jit()
def _pack_objects(
    sizes: F64,
    exponents: F64,
    quaternions: F64,
    voxel_size: float,
    frame0: F64,
    radius: F64,
    shape: F64,
    reach: F64,
    half: I64,
    snap: float,
) -> bool:
    """Fill the per-object constants of :class:`_Objects` from (M, 3) sizes, (M, 2) exponents
    and (M, 4) quaternions (x, y, z, w); True when every object is upright
    (``columns.upright_objects``: R[0:2, 2] = R[2, 0:2] = 0 exactly) once those tilted by θ
    with θ ‖a‖ ≤ ``snap`` (metres) are swung upright (:func:`_swing_upright`)."""
    upright = True
    for m in range(sizes.shape[0]):
        q = quaternions[m]
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        x, y, z, w = q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz, xw, yw, zw = x * y, x * z, y * z, x * w, y * w, z * w
        r = frame0[m]  # poses.quaternion_to_matrix
        r[0, 0], r[0, 1], r[0, 2] = 1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw)
        r[1, 0], r[1, 1], r[1, 2] = 2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw)
        r[2, 0], r[2, 1], r[2, 2] = 2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy)
        a, e1, e2 = sizes[m], exponents[m, 0], exponents[m, 1]
        radius[m] = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        if not (r[0, 2] == 0 and r[1, 2] == 0 and r[2, 0] == 0 and r[2, 1] == 0):
            upright = upright and _swing_upright(r, radius[m], snap)
        for k in range(3):
            shape[m, _A + k] = a[k]
            shape[m, _LOG_A + k] = math.log(a[k])
            reach[m, k] = a[k] * (1 + 2 * _CULL_SLACK) + _CULL_SLACK * voxel_size
        shape[m, _TWO_E1], shape[m, _TWO_E2] = 2.0 / e1, 2.0 / e2
        shape[m, _RATIO], shape[m, _HALF_E1] = e2 / e1, 0.5 * e1
        for k in range(2):
            half[m, k] = max(int(np.ceil(a[k] / voxel_size)), 1)
    return upright


@_jit()
def _swing_upright(r: F64, radius: float, snap: float) -> bool:
    """Turn the (3, 3) rotation ``r`` in place into the nearest upright one when its tilt θ (the
    angle of its z-axis from the nearer of ±e_z) moves its surface by at most ``snap`` metres
    (θ · ``radius`` ≤ snap, ``radius`` = ‖a‖); returns whether it did.

    The swing is the rotation by θ about z × t (t = ±e_z, Rodrigues' formula
    ``S = I + K + K² / (1 + cos θ)``, K the cross-product matrix of z × t): it keeps the yaw
    of the object's own x-axis to O(θ²). The rotation's upright entries are then set exactly.
    """
    zx, zy, zz = r[0, 2], r[1, 2], r[2, 2]
    side = 1.0 if zz >= 0 else -1.0
    tilt = math.atan2(math.sqrt(zx * zx + zy * zy), abs(zz))
    if not tilt * radius <= snap:
        return False
    kx, ky = side * zy, -side * zx  # z × (side e_z); its z-component is 0
    w = 1 / (1 + abs(zz))
    # The top rows of S (its bottom row only feeds the entries set exactly below), times r.
    s00, s01, s02 = 1 - ky * ky * w, kx * ky * w, ky
    s10, s11, s12 = kx * ky * w, 1 - kx * kx * w, -kx
    for col in range(2):
        top, middle = r[0, col], r[1, col]
        r[0, col] = s00 * top + s01 * middle + s02 * r[2, col]
        r[1, col] = s10 * top + s11 * middle + s12 * r[2, col]
    r[0, 2] = r[1, 2] = r[2, 0] = r[2, 1] = 0.0
    r[2, 2] = side
    return True


@_jit()
def lay_out(m: int, objects: _Objects, d: float) -> int:
    """The layers n of object m's columns into ``objects.layers``, as ``geometry._column_layout``
    computes them, bit for bit; returns the object's voxel count Σ 2n (this kernel's voxel
    loop and :mod:`~sqpd.models.measure_kernel` both lay their objects out here).

    The grid is symmetric about the object's x- and y-planes, bit for bit (the centres of
    columns ix and 2h_x − 1 − ix are ±x exactly, and only |x| enters), so one quadrant is
    computed and mirrored: a quarter of the transcendental calls. A shape too thin to hold a
    voxel centre (every n = 0) keeps one layer in the columns inside it, or in its innermost
    column if none is, so that every object has voxels.
    """
    hx, hy = objects.half[m, 0], objects.half[m, 1]
    shape = objects.shape[m]
    two_e2, ratio, half_e1 = shape[_TWO_E2], shape[_RATIO], shape[_HALF_E1]
    # log|x/a1|^(2/e2) of the rows ix < h_x and log|y/a2|^(2/e2) of the columns iy < h_y.
    scaled_x = np.empty(hx)
    scaled_y = np.empty(hy)
    for ix in range(hx):
        scaled_x[ix] = two_e2 * (math.log(abs((ix - hx + 0.5) * d)) - shape[_LOG_A])
    for iy in range(hy):
        scaled_y[iy] = two_e2 * (math.log(abs((iy - hy + 0.5) * d)) - shape[_LOG_A + 1])
    layers = objects.layers
    first = objects.first[m]
    ny = 2 * hy
    total = 0
    innermost = math.inf
    for ix in range(hx):
        low, high = first + ix * ny, first + (2 * hx - 1 - ix) * ny
        for iy in range(hy):
            radial = math.exp(ratio * _logaddexp(scaled_x[ix], scaled_y[iy]))
            z_max = shape[_A + 2] * max(1 - radial, 0.0) ** half_e1
            n = int(np.floor(z_max / d + 0.5))
            mirror = ny - 1 - iy
            layers[low + iy] = layers[low + mirror] = n
            layers[high + iy] = layers[high + mirror] = n
            total += n
            innermost = min(innermost, radial)
    if total > 0:
        return 8 * total
    for ix in range(hx):
        low, high = first + ix * ny, first + (2 * hx - 1 - ix) * ny
        for iy in range(hy):
            radial = math.exp(ratio * _logaddexp(scaled_x[ix], scaled_y[iy]))
            if radial < 1 or radial <= innermost:
                mirror = ny - 1 - iy
                layers[low + iy] = layers[low + mirror] = 1
                layers[high + iy] = layers[high + mirror] = 1
                total += 1
    return 8 * total


@_jit()
def footprint_columns(
    ri: F64, rj: F64, vx: float, vy: float, reach: F64, hx: int, hy: int, d: float
) -> tuple[int, int, int, int]:
    """The columns of i centred in the bounding rectangle, in i's frame, of j's inflated
    footprint (the cull of ``columns.upright_candidates``): ix ∈ [fx, lx], iy ∈ [fy, ly].

    Args:
        ri, rj: (3, 3) rotations of i and j. vx, vy: t_j − t_i in the world's xy, metres.
        reach: (3,) j's inflated half-lengths, metres. hx, hy: i's column half-counts.
        d: the voxel edge, metres.

    Returns:
        (fx, lx, fy, ly); the range is empty where lx < fx or ly < fy.
    """
    centre_x = ri[0, 0] * vx + ri[1, 0] * vy
    centre_y = ri[0, 1] * vx + ri[1, 1] * vy
    width_x = (
        abs(ri[0, 0] * rj[0, 0] + ri[1, 0] * rj[1, 0]) * reach[0]
        + abs(ri[0, 0] * rj[0, 1] + ri[1, 0] * rj[1, 1]) * reach[1]
    )
    width_y = (
        abs(ri[0, 1] * rj[0, 0] + ri[1, 1] * rj[1, 0]) * reach[0]
        + abs(ri[0, 1] * rj[0, 1] + ri[1, 1] * rj[1, 1]) * reach[1]
    )
    off_x, off_y = hx - 0.5, hy - 0.5
    fx = max(np.ceil((centre_x - width_x) / d + off_x), 0.0)
    lx = min(np.floor((centre_x + width_x) / d + off_x), 2.0 * hx - 1)
    fy = max(np.ceil((centre_y - width_y) / d + off_y), 0.0)
    ly = min(np.floor((centre_y + width_y) / d + off_y), 2.0 * hy - 1)
    # Far outside the grid the floats may exceed int64: clip to one past the grid first.
    return (
        int(fx) if fx <= 2 * hx else 2 * hx,
        int(lx) if lx >= -1 else -1,
        int(fy) if fy <= 2 * hy else 2 * hy,
        int(ly) if ly >= -1 else -1,
    )


@_jit()
def _pair(
    i: int,
    j: int,
    frame: F64,
    origin: F64,
    objects: _Objects,
    d: float,
    normalized: bool,
    sums: F64,
) -> float:
    """The voxels of i inside j: returns their deepest δ_p (metres) and writes Σ (g, q × g),
    g = ∂δ_p/∂q, over them into ``sums`` (6,) (q in j's frame, metres).

    Culls and arithmetic of ``columns.upright_candidates``, ``candidate_points``,
    ``voxel_depths`` and ``voxel_depth_gradient``, in their order.
    """
    for k in range(6):
        sums[k] = 0.0
    deepest = 0.0
    ri, rj = frame[i], frame[j]
    shape = objects.shape[j]
    a2, ratio, half_e1 = shape[_A + 2], shape[_RATIO], shape[_HALF_E1]
    reach = objects.reach[j]

    # The columns of i in the bounding rectangle, in i's frame, of j's inflated footprint.
    vx, vy = origin[j, 0] - origin[i, 0], origin[j, 1] - origin[i, 1]
    hx, hy = objects.half[i, 0], objects.half[i, 1]
    off_x, off_y = hx - 0.5, hy - 0.5
    fx, lx, fy, ly = footprint_columns(ri, rj, vx, vy, reach, hx, hy, d)

    for ix in range(int(fx), int(lx) + 1):
        for iy in range(int(fy), int(ly) + 1):
            n = objects.layers[objects.first[i] + ix * 2 * hy + iy]
            if n == 0:
                continue  # the column misses i (the torch path gets an empty cut)
            x, y = (ix - off_x) * d, (iy - off_y) * d
            # The column's base T_j⁻¹ T_i (x, y, 0), as penetration._column_segments has it …
            qx, qy, base_z = column_base(ri, rj, origin[i], origin[j], x, y)
            # … each cut to |z| < a3 (1 + slack − g^(e2/e1))^(e1/2) at its (x, y) in j's frame.
            cx, cy, sx, sy = planar_logs(qx, qy, shape)
            radial_xy = math.exp(ratio * _logaddexp(sx, sy))
            height = a2 * max(1 + _CULL_SLACK - radial_xy, 0.0) ** half_e1
            nf = float(n)
            kf = max(np.ceil((-height - base_z) / d + (nf - 0.5)), 0.0)
            kl = min(np.floor((height - base_z) / d + (nf - 0.5)), 2 * nf - 1)
            if kl < kf:
                continue
            start = kf - nf + 0.5

            # The terms of δ_p that depend on q_x, q_y only, then each voxel's δ_p and ∂δ_p/∂q.
            xy = planar_terms(qx, qy, (cx, cy, sx, sy), shape)
            for r in range(int(kl - kf) + 1):
                qz = base_z + (start + r) * d
                depth, gx, gy, gz = point_depth(xy, qz, shape, normalized)
                if not depth > 0:
                    continue  # outside j (or on its surface): δ_p = 0, no gradient
                deepest = max(deepest, depth)
                sums[0] += gx
                sums[1] += gy
                sums[2] += gz
                sums[3] += qy * gz - qz * gy
                sums[4] += qz * gx - qx * gz
                sums[5] += qx * gy - qy * gx
    return deepest


@_jit()
def _evaluate_scene(
    b: int, objects: _Objects, frame: F64, origin: F64, d: float, normalized: bool, gradient: F64
) -> float:
    """Scene b at the poses ``frame`` (M, 3, 3), ``origin`` (M, 3): returns its deepest δ_p and
    writes Σ ∂δ_p/∂(x, y, θ) (no d³; ``planar_gradient``) into its objects' rows of
    ``gradient`` (M, 3)."""
    n = objects.object_of.shape[1]
    sums = np.empty(6)
    # Per pair: (i, j) and (∂x, ∂y, ∂θ of i, ∂θ of j), so that the objects' sums are added in
    # planar_gradient's order: the i-parts of all pairs, then the j-parts.
    ends = np.empty((n * n, 2), dtype=np.int64)
    terms = np.empty((n * n, 4))
    count = 0
    deepest = 0.0
    for si in range(n):
        i = objects.object_of[b, si]
        if i < 0:
            continue
        for sj in range(n):
            j = objects.object_of[b, sj]
            if j < 0 or sj == si:
                continue
            dx = origin[i, 0] - origin[j, 0]
            dy = origin[i, 1] - origin[j, 1]
            dz = origin[i, 2] - origin[j, 2]
            if not math.sqrt(dx * dx + dy * dy + dz * dz) < objects.radius[i] + objects.radius[j]:
                continue
            deepest = max(deepest, _pair(i, j, frame, origin, objects, d, normalized, sums))
            rj = frame[j]
            world_x = rj[0, 0] * sums[0] + rj[0, 1] * sums[1] + rj[0, 2] * sums[2]
            world_y = rj[1, 0] * sums[0] + rj[1, 1] * sums[1] + rj[1, 2] * sums[2]
            turn = rj[2, 0] * sums[3] + rj[2, 1] * sums[4] + rj[2, 2] * sums[5]
            lever_x, lever_y = origin[j, 0] - origin[i, 0], origin[j, 1] - origin[i, 1]
            ends[count, 0], ends[count, 1] = i, j
            terms[count, 0], terms[count, 1] = world_x, world_y
            terms[count, 2] = turn + (lever_x * world_y - lever_y * world_x)
            terms[count, 3] = -turn
            count += 1
    for s in range(n):
        m = objects.object_of[b, s]
        if m >= 0:
            gradient[m, 0] = gradient[m, 1] = gradient[m, 2] = 0.0
    for p in range(count):
        i = ends[p, 0]
        gradient[i, 0] += terms[p, 0]
        gradient[i, 1] += terms[p, 1]
        gradient[i, 2] += terms[p, 2]
    for p in range(count):
        j = ends[p, 1]
        gradient[j, 0] += -terms[p, 0]
        gradient[j, 1] += -terms[p, 1]
        gradient[j, 2] += terms[p, 3]
    return deepest


@_jit()
def _pose(m: int, objects: _Objects, xy: F64, yaw: F64, frame: F64, origin: F64) -> None:
    """Object m's current pose: R = R_z(θ) R0 (``yaw_matrix(yaw) @ R0``), t = t0 + (x, y, 0)."""
    c, s = math.cos(yaw[m]), math.sin(yaw[m])
    r0 = objects.frame0[m]
    for col in range(3):
        frame[m, 0, col] = c * r0[0, col] + -s * r0[1, col]
        frame[m, 1, col] = s * r0[0, col] + c * r0[1, col]
        frame[m, 2, col] = r0[2, col]
    origin[m, 0] = objects.origin0[m, 0] + xy[m, 0]
    origin[m, 1] = objects.origin0[m, 1] + xy[m, 1]
    origin[m, 2] = objects.origin0[m, 2]


@_jit()
def _repulse_scene(b: int, objects: _Objects, settings: _Settings, loop: _Loop) -> None:
    """Lay out scene b's objects and run its loop (``_LoopState.check`` and ``descend``)."""
    d = settings.voxel_size
    slots = objects.object_of[b]
    for m in slots:
        if m >= 0:
            lay_out(m, objects, d)
    for step in range(settings.max_iterations + 1):
        if settings.stop[0]:
            return
        for m in slots:
            if m >= 0:
                _pose(m, objects, loop.xy, loop.yaw, loop.frame, loop.origin)
        deepest = _evaluate_scene(
            b, objects, loop.frame, loop.origin, d, settings.normalized, loop.gradient
        )
        loop.depth[b] = deepest
        if step == 0:
            loop.initial_depth[b] = deepest
        if deepest <= settings.tolerance[b]:
            loop.converged[b] = True
            return
        if step == settings.max_iterations:
            return
        for m in slots:
            if m < 0:
                continue
            # _clip_norm: step · cap / max(‖step‖, cap).
            step_x = settings.rate_xy * (loop.gradient[m, 0] * settings.volume)
            step_y = settings.rate_xy * (loop.gradient[m, 1] * settings.volume)
            step_yaw = settings.rate_yaw * (loop.gradient[m, 2] * settings.volume)
            if settings.cap_xy > 0:
                cap = settings.cap_xy
                scale = cap / max(math.sqrt(step_x * step_x + step_y * step_y), cap)
                step_x, step_y = step_x * scale, step_y * scale
            if settings.cap_yaw > 0:
                step_yaw = step_yaw * (settings.cap_yaw / max(abs(step_yaw), settings.cap_yaw))
            loop.xy[m, 0] = loop.xy[m, 0] - step_x
            loop.xy[m, 1] = loop.xy[m, 1] - step_y
            loop.yaw[m] = loop.yaw[m] - step_yaw
        loop.iterations[b] += 1


@_jit()
def _repulse_serial(objects: _Objects, settings: _Settings, loop: _Loop) -> None:
    """:func:`_repulse_scene` of every scene, one after the other."""
    for b in range(objects.object_of.shape[0]):
        _repulse_scene(b, objects, settings, loop)


@_jit(parallel=True)
def _repulse_parallel(objects: _Objects, settings: _Settings, loop: _Loop) -> None:
    """:func:`_repulse_scene` of every scene, in parallel: scenes touch disjoint rows."""
    for b in numba.prange(objects.object_of.shape[0]):
        _repulse_scene(b, objects, settings, loop)


@_jit()
def _evaluate(objects: _Objects, d: float, normalized: bool, loop: _Loop) -> None:
    """Lay out every scene and evaluate it (:func:`_evaluate_scene`) at the input poses: writes
    ``loop.depth`` (B,) and ``loop.gradient`` (M, 3)."""
    for b in range(objects.object_of.shape[0]):
        for m in objects.object_of[b]:
            if m >= 0:
                lay_out(m, objects, d)
                _pose(m, objects, loop.xy, loop.yaw, loop.frame, loop.origin)
        loop.depth[b] = _evaluate_scene(
            b, objects, loop.frame, loop.origin, d, normalized, loop.gradient
        )


class _Packed(NamedTuple):
    """A batch in the kernel's form: the objects, and each one's (M,) scene and slot."""

    objects: _Objects
    scene: I64
    slot: I64


@_jit()
def _packed_arrays(
    sizes: F64,
    exponents: F64,
    positions: F64,
    quaternions: F64,
    mask: Flags,
    voxel_size: float,
    snap: float,
) -> tuple[bool, _Objects, I64, I64]:
    """:func:`_pack` on the (B, N, ·) arrays of a batch (any float dtype, read as float64) and
    its (B, N) mask: ``(upright, objects, scene (M,), slot (M,))``."""
    b, n = mask.shape
    m = 0
    for s in range(b):
        for k in range(n):
            m += 1 if mask[s, k] else 0
    object_of = np.full((b, n), -1, dtype=np.int64)
    scene_of, slot_of = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64)
    a, e = np.empty((m, 3)), np.empty((m, 2))
    origin0, q = np.empty((m, 3)), np.empty((m, 4))
    i = 0
    for s in range(b):
        for k in range(n):
            if not mask[s, k]:
                continue
            object_of[s, k], scene_of[i], slot_of[i] = i, s, k
            a[i, 0], a[i, 1], a[i, 2] = sizes[s, k, 0], sizes[s, k, 1], sizes[s, k, 2]
            e[i, 0], e[i, 1] = exponents[s, k, 0], exponents[s, k, 1]
            origin0[i, 0], origin0[i, 1] = positions[s, k, 0], positions[s, k, 1]
            origin0[i, 2] = positions[s, k, 2]
            for c in range(4):
                q[i, c] = quaternions[s, k, c]
            i += 1
    frame0, radius = np.empty((m, 3, 3)), np.empty(m)
    shape, reach, half = np.empty((m, 10)), np.empty((m, 3)), np.empty((m, 2), dtype=np.int64)
    upright = _pack_objects(a, e, q, voxel_size, frame0, radius, shape, reach, half, snap)
    first = np.empty(m, dtype=np.int64)
    columns = 0
    for i in range(m):
        first[i] = columns
        columns += 4 * half[i, 0] * half[i, 1]
    layers = np.zeros(columns, dtype=np.int64)
    objects = _Objects(object_of, a, e, frame0, origin0, radius, shape, reach, half, first, layers)
    return upright, objects, scene_of, slot_of


def _pack(scene: SceneBatch, voxel_size: float, snap: float = UPRIGHT_SNAP) -> _Packed | None:
    """The objects of a batch with at least one object, in float64; None when one is tilted by
    more than ``snap`` allows (metres, :data:`~sqpd.models.configs.UPRIGHT_SNAP`: those tilted
    less are packed upright). One compiled call (the numpy steps cost more than the work)."""
    upright, objects, scene_of, slot_of = _packed_arrays(
        scene.sizes.detach().numpy(),
        scene.exponents.detach().numpy(),
        scene.positions.detach().numpy(),
        scene.quaternions.detach().numpy(),
        scene.mask.numpy(),
        voxel_size,
        snap,
    )
    return _Packed(objects, scene_of, slot_of) if upright else None


def _new_loop(m: int, b: int) -> _Loop:
    return _Loop(
        frame=np.empty((m, 3, 3)),
        origin=np.empty((m, 3)),
        gradient=np.zeros((m, 3)),
        xy=np.zeros((m, 2)),
        yaw=np.zeros(m),
        iterations=np.zeros(b, dtype=np.int64),
        converged=np.zeros(b, dtype=np.bool_),
        depth=np.zeros(b),
        initial_depth=np.zeros(b),
    )


@_jit()
def _apply_offsets(
    xy: F64,
    yaw: F64,
    scene_of: I64,
    slot_of: I64,
    positions: F64,
    quaternions: F64,
    displacement: F64,
) -> None:
    """Write the (M, 2) xy and (M,) yaw offsets (metres, radians) of the packed objects into
    ``displacement`` (B, N, 3) (zeros) and apply them to ``positions`` (B, N, 3) and
    ``quaternions`` (B, N, 4) (x, y, z, w) in place, as ``repulsion_loop._displaced`` does
    (``yaw_quaternion_product``): objects with zero offsets are left as they are."""
    for m in range(scene_of.shape[0]):
        s, k = scene_of[m], slot_of[m]
        dx, dy, turn = xy[m, 0], xy[m, 1], yaw[m]
        displacement[s, k, 0], displacement[s, k, 1], displacement[s, k, 2] = dx, dy, turn
        if dx == 0 and dy == 0 and turn == 0:
            continue
        positions[s, k, 0] += dx
        positions[s, k, 1] += dy
        c, sn = math.cos(0.5 * turn), math.sin(0.5 * turn)
        q = quaternions[s, k]
        x, y, z, w = q[0], q[1], q[2], q[3]
        q[0], q[1], q[2], q[3] = c * x - sn * y, c * y + sn * x, c * z + sn * w, c * w - sn * z


def result_of(
    scene: SceneBatch,
    packed: _Packed,
    loop: _Loop,
    iterations: I64,
    converged: Flags,
    depth: F64,
    initial_depth: F64,
) -> RepulsionResult:
    """The result of a compiled run: ``loop``'s offsets applied to the input poses
    (:func:`applied`) and the (B,) records given, depths in the scene's dtype."""
    positions, quaternions, displacement = applied(scene, packed, loop)
    kind = displacement.dtype
    return _repulsion.RepulsionResult(
        positions=torch.from_numpy(positions),
        quaternions=torch.from_numpy(quaternions),
        displacement=torch.from_numpy(displacement),
        iterations=torch.from_numpy(iterations),
        converged=torch.from_numpy(converged),
        max_depth=torch.from_numpy(depth.astype(kind, copy=False)),
        initial_max_depth=torch.from_numpy(initial_depth.astype(kind, copy=False)),
    )


def applied(scene: SceneBatch, packed: _Packed, loop: _Loop) -> tuple[F64, F64, F64]:
    """The loop's offsets applied to the input poses in the scene's dtype: (B, N, 3) positions,
    (B, N, 4) quaternions and (B, N, 3) displacement (Δx, Δy, Δyaw), numpy arrays of the
    scene's dtype; objects that did not move keep their input poses bit for bit."""
    kind = scene.positions.detach().numpy().dtype
    xy, yaw = loop.xy, loop.yaw
    if kind != np.float64:  # the offsets as the scene's dtype holds them
        xy, yaw = xy.astype(kind).astype(np.float64), yaw.astype(kind).astype(np.float64)
    positions = np.array(scene.positions.detach().numpy(), dtype=np.float64)
    quaternions = np.array(scene.quaternions.detach().numpy(), dtype=np.float64)
    displacement = np.zeros(positions.shape)
    _apply_offsets(xy, yaw, packed.scene, packed.slot, positions, quaternions, displacement)
    return (positions.astype(kind, copy=False), quaternions.astype(kind, copy=False),
            displacement.astype(kind, copy=False))  # fmt: skip


def _column_objects(packed: _Packed, voxel_size: float) -> ColumnObjects:
    """The packed objects as :class:`~sqpd.models.columns.ColumnObjects` (tensors sharing the
    kernel's arrays; ``layers`` is complete once the kernel has run on every scene)."""
    o = packed.objects
    t = torch.from_numpy
    half = t(o.half)
    valid = o.object_of >= 0
    radius = o.radius[np.maximum(o.object_of, 0)]
    n = o.object_of.shape[1]
    return ColumnObjects(
        scene=t(packed.scene),
        slot=t(packed.slot),
        index=t(o.object_of),
        sizes=t(o.sizes),
        exponents=t(o.exponents),
        columns=ColumnGrid(half, t(o.first), t(o.layers), voxel_size),
        shape=t(o.shape),
        reach=t(o.reach),
        offset=half.to(torch.float64) - 0.5,
        top=2 * half.to(torch.float64) - 1,
        pair_ok=t(valid[:, :, None] & valid[:, None, :] & ~np.eye(n, dtype=np.bool_)),
        radius_sum=t(radius[:, :, None] + radius[:, None, :]),
    )


def voxel_settings(
    config: RepulsionConfig, beta: float, tolerance: Tensor, stop: Flags | None = None
) -> _Settings:
    """The voxel loop's settings from ``config``, β (clamped to [−0.999, 0.999] as
    :func:`~sqpd.models.repulsion.repulse` clamps it), each scene's (B,) tolerance, metres,
    and the stop flag (None: a fresh unset one)."""
    beta = min(max(float(beta), -0.999), 0.999)
    return _Settings(
        voxel_size=float(config.voxel_size),
        normalized=config.distance == "normalized",
        tolerance=np.ascontiguousarray(tolerance.detach().numpy(), dtype=np.float64),
        volume=float(config.voxel_size) ** 3,
        rate_xy=(1 + beta) * config.step_weight,
        rate_yaw=(1 - beta) * config.step_weight,
        cap_xy=float(config.max_translation_step or -1.0),
        cap_yaw=float(config.max_rotation_step or -1.0),
        max_iterations=int(config.max_iterations),
        stop=np.zeros(1, dtype=np.bool_) if stop is None else stop,
    )


def repulse_upright(
    scene: SceneBatch,
    config: RepulsionConfig,
    beta: float,
    tolerance: Tensor,
    stop: Flags | None = None,
) -> RepulsionResult | None:
    """The voxel loop of :func:`~sqpd.models.repulsion.repulse` without a graph
    (``repulsion._repulse_analytic``), compiled, for upright scenes.

    Args:
        scene: B scenes of up to N objects, world frame (metres; quaternions x, y, z, w), of
            any float dtype: the loop runs in float64, its offsets are applied to the input
            poses in the scene's dtype.
        config: the repulsion settings.
        beta: β; clamped to [−0.999, 0.999] as :func:`~sqpd.models.repulsion.repulse` does.
        tolerance: (B,) each scene's voxel rule, metres: the loop stops a scene once its
            deepest voxel depth is at most this (``_repulse_analytic``'s ``tolerance``).
        stop: a (1,) bool stop flag (:func:`sqpd.models.deadline.flag_of`): once another
            thread sets it the loop ends before its next iteration and the result is partial
            (the caller checks the flag and drops it). None: never stops early.

    Returns:
        What ``_repulse_analytic`` returns, up to float rounding (in float32 scenes the
        torch path rounds to float32 at every step, this loop does not), or None when an
        object is tilted (its z-axis is not ±e_z) by more than ``config.upright_snap``
        allows: the caller then takes the torch path. Objects tilted less are repulsed
        upright (their surfaces moved by at most ``upright_snap``), the answer keeps the tilt.
    """
    if tuple(tolerance.shape) != (scene.num_scenes,):
        raise ValueError(f"tolerance must have shape ({scene.num_scenes},), got {tolerance.shape}")
    if not scene.mask.numpy().any():
        return _nothing_to_do(scene)
    packed = _pack(scene, config.voxel_size, config.upright_snap)
    if packed is None:
        return None
    settings = voxel_settings(config, beta, tolerance, stop)
    b = scene.num_scenes
    loop = _new_loop(packed.scene.shape[0], b)
    if b >= PARALLEL_MIN_SCENES and numba.get_num_threads() > 1:
        _repulse_parallel(packed.objects, settings, loop)
    else:
        _repulse_serial(packed.objects, settings, loop)

    return result_of(
        scene, packed, loop, loop.iterations, loop.converged, loop.depth, loop.initial_depth
    )


def _nothing_to_do(scene: SceneBatch) -> RepulsionResult:
    """The result for a batch without any object (which ``ColumnObjects`` cannot pack)."""
    b = scene.num_scenes
    return _repulsion.RepulsionResult(
        positions=scene.positions,
        quaternions=scene.quaternions,
        displacement=scene.positions.new_zeros((*scene.mask.shape, 3)),
        iterations=torch.zeros(b, dtype=torch.long),
        converged=torch.ones(b, dtype=torch.bool),
        max_depth=scene.positions.new_zeros(b),
        initial_max_depth=scene.positions.new_zeros(b),
    )


class UprightEvaluation(NamedTuple):
    """One evaluation of upright scenes by the kernel, float64.

    Attributes:
        deepest: (B,) deepest voxel depth δ_p, metres.
        gradient: (B, N, 3) ∂V/∂(x, y, yaw) of every object (m³; m⁴ per radian), 0 for padding.
        objects: the packed objects with the kernel's column layout.
    """

    deepest: Tensor
    gradient: Tensor
    objects: ColumnObjects


def evaluate_upright(
    scene: SceneBatch,
    voxel_size: float,
    distance: Distance = "normalized",
    snap: float = UPRIGHT_SNAP,
) -> UprightEvaluation:
    """The kernel's deepest depth and ∇V at the given poses, without stepping (a test hook,
    to compare against the torch column path); objects tilted by θ with θ ‖a‖ ≤ ``snap``
    (metres) are evaluated upright.

    Raises:
        ValueError: an object is tilted, or the batch holds no object.
    """
    packed = _pack(scene, voxel_size, snap) if bool(scene.mask.any()) else None
    if packed is None:
        raise ValueError("evaluate_upright needs at least one object, and all of them upright")
    loop = _new_loop(packed.scene.shape[0], scene.num_scenes)
    _evaluate(packed.objects, float(voxel_size), distance == "normalized", loop)
    out = torch.zeros((*scene.mask.shape, 3), dtype=torch.float64)
    out[torch.from_numpy(packed.scene), torch.from_numpy(packed.slot)] = (
        torch.from_numpy(loop.gradient) * voxel_size**3
    )
    return UprightEvaluation(torch.from_numpy(loop.depth), out, _column_objects(packed, voxel_size))
