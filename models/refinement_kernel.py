"""The surface separation of :func:`~sqpd.models.refinement.separate` as compiled scalar code.

The torch separation spends ~10 ms per Gauss–Newton step of one scene dispatching small tensor
operations. For scenes whose objects are all upright (z-axis ±e_z, the test of
:mod:`~sqpd.models.repulsion_kernel`) this module runs the same algorithm as float64 scalar
loops compiled by numba: the same samples (:func:`~sqpd.models.refinement.surface_samples`,
made by :mod:`~sqpd.models.sampling_kernel`), the same samples inside other objects, depths δ
and gradients ∂δ/∂q
(:func:`~sqpd.models.columns.voxel_depths`, :func:`~sqpd.models.columns.voxel_depth_gradient`),
normal equations and capped steps, so the result is the torch path's up to float rounding
(~1e-15 m in float64).

The loop of one scene (scenes are independent, so a batch runs in parallel over scenes)::

    for step in 0 … iterations:
        R_m = R_z(θ_m) R0_m, t_m = t0_m + (x_m, y_m, 0) for every object m
        for every ordered pair (i, j), i ≠ j, with ‖t_i − t_j‖ < ‖a_i‖ + ‖a_j‖:
            for every patch of i whose sphere (centre c, radius ρ) reaches j's box,
                    |R_jᵀ (R_i c + t_i − t_j)|_k ≤ a_j,k + ρ, and so does its bounding box:
                for every sample p of the patch with q = R_jᵀ (R_i p + t_i − t_j) in j's box:
                    δ(q), and where δ > 0: G = R_j ∂δ/∂q, w = R_j q + t_j and
                    J_i = (G_x, G_y, [(w − t_i) × G]_z), J_j = −(G_x, G_y, [(w − t_j) × G]_z);
                    g_m += (δ + margin) J_m, H_m += J_m J_mᵀ for m = i, j (margin: a share
                    of the tolerance, refinement.MARGIN_SHARE)
        (on the coarse samples alone while the scene is coarse: once those are within the
        tolerance, the same poses again on every sample, and every sample from then on)
        deepest = max δ; stop if deepest ≤ tolerance_b (separated) or step = iterations
        every object with tr H_m > 0 takes the step
            Δ = −½ S (S H_m S + λ diag(w))⁻¹ S g_m,  S = diag(1, 1, 1/‖a_m‖),
            λ = 10⁻³ tr(S H_m S), w = (1/(1 + β), 1/(1 + β), 1/(1 − β)),
        with (Δx, Δy) and Δθ capped; iterations += 1

The pair's boxes (a separating-axis test, :func:`_box_gap`), the patch's bounding box, and for
objects j with e2 ≥ 1 (round footprints) the ellipse (q_x/a1)² + (q_y/a2)² ≤ 1 that holds their
footprint, are extra culls of this module: they drop only samples that lie outside j by far
more than rounding, so the samples inside, and the result, are those of the torch path. So is
leaving unsampled the objects far from all others (:data:`SAMPLE_REACH`, :func:`with_samples`).

The per-point depth is :func:`~sqpd.models.depth_kernel.point_depth`, the one implementation
the voxel kernel and the measurement use too.

Shapes: B scenes of N slots, M packed objects, Q_k patches and T_k samples of shape k. Metres,
radians, world frame.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple, TypeVar

import numba
import numpy as np
import torch
from numba.typed import List
from torch import Tensor

from sqpd.models.columns import _A
from sqpd.models.configs import COARSE_STRIDE, SURFACE_SPACING, UPRIGHT_SNAP, Distance
from sqpd.models.depth_kernel import F64, I64, Flags, _jit, planar_logs, planar_terms, point_depth
from sqpd.models.refinement import MARGIN_SHARE, PATCH, Separation
from sqpd.models.repulsion_kernel import _Loop, _new_loop, _Objects, _pack, _pose
from sqpd.models.sampling_kernel import face_grid, sample_point, shape_grid
from sqpd.models.scene import SceneBatch

#: From this many scenes on (and with more than one numba thread) a batch runs in parallel over
#: scenes. A scene costs ~0.1–1 ms here, so the thread launch (~10 µs) pays off early.
PARALLEL_MIN_SCENES = 4

#: The voxel edge given to ``repulsion_kernel._pack``, metres: only its column fields depend on
#: it and this kernel does not read them; 1 m keeps them to 4 columns per object.
_NO_VOXELS = 1.0


#: Samples with (q_x/a1)² + (q_y/a2)² above this lie outside a footprint with e2 ≥ 1: then
#: log f ≥ (e2/e1) log(1 + 1e-9) > 2e-10, far above the rounding of log f (~1e-14).
_ELLIPSE = 1 + 1e-9


#: Metres by which a patch's box is widened in its cull: far above the rounding of its corners
#: in j's frame (~1e-17 m), far below the sample spacing.
_PATCH_SLACK = 1e-9

#: Only objects whose world bounding box comes within this many metres of another object's at
#: the input poses are sampled before a call (:func:`_sampled_objects`): on the test split's
#: predicted scenes 44 % of the objects (5–6 objects: 70 %), where every object was sampled.
#: Should an object without samples come so close that its box meets another's, the scene
#: stops and the call runs again with every object sampled (:func:`with_samples`).
SAMPLE_REACH = 0.01


class _Samples(NamedTuple):
    """The surface samples of the M packed objects, by shape (see :class:`_Library`), in the
    compact form of :func:`~sqpd.models.sampling_kernel.shape_grid` (the samples themselves are
    made by :func:`~sqpd.models.sampling_kernel.sample_point` patch by patch).

    Attributes:
        grids: per shape, its grid values and ray scales. faces: per shape, (3, 6) its face
            table. blocks: per shape, (Q_k, 3) each patch's face, first row and first column.
        patches: per shape, (Q_k, 10) each patch's centre (object frame) and radius, then its
            bounding box's centre and half-sizes (metres).
        shape_of: (M,) each object's shape, −1 for an object without samples (its box is far
            from every other object's, :data:`SAMPLE_REACH`).
        missing: (B,) bool, written by the kernel: the scene stopped where it needed the
            samples of an object without them.
    """

    grids: Sequence[F64]
    faces: Sequence[I64]
    blocks: Sequence[I64]
    patches: Sequence[F64]
    shape_of: I64
    missing: Flags


class _SurfaceSettings(NamedTuple):
    """The separation's settings: the depth measure, each scene's tolerance (B,) (metres), the
    damping weights 1/(1 ± β), the translation and yaw caps (≤ 0 for none), the step cap, the
    stop flag (a (1,) bool array another thread may set: the loop then ends before its next
    step, :mod:`sqpd.models.deadline`) and the coarse samples' stride (1: none)."""

    normalized: bool
    tolerance: F64
    weight_xy: float
    weight_yaw: float
    cap_xy: float
    cap_yaw: float
    iterations: int
    stop: Flags
    coarse_stride: int


@_jit()
def _box_gap(fi: F64, ti: F64, ai: F64, fj: F64, tj: F64, aj: F64) -> float:
    """The largest gap between the boxes |x_k| ≤ a_k of two upright objects (frames f (3, 3),
    centres t (3,), half-lengths a (3,)) along a separating axis of theirs: world z and the
    four planar axes of their footprints, metres (≤ 0: the boxes meet, or come within
    rounding). Every sample of an object, and every point inside it, lies in its box."""
    gap: float = abs(ti[2] - tj[2]) - abs(fi[2, 2]) * ai[2] - abs(fj[2, 2]) * aj[2]
    dx, dy = ti[0] - tj[0], ti[1] - tj[1]
    for f in (fi, fj):
        for c in range(2):
            nx, ny = f[0, c], f[1, c]  # a footprint axis (unit)
            reach_i = _reach(nx, ny, fi, ai)
            reach_j = _reach(nx, ny, fj, aj)
            gap = max(gap, abs(nx * dx + ny * dy) - reach_i - reach_j)
    return gap


@_jit()
def _reach(nx: float, ny: float, f: F64, a: F64) -> float:
    """The half-width of an upright box (frame f (3, 3), half-lengths a (3,)) along the planar
    unit axis (nx, ny), metres."""
    return float(a[0] * abs(nx * f[0, 0] + ny * f[1, 0]) + a[1] * abs(nx * f[0, 1] + ny * f[1, 1]))


@_jit()
def _sampled_objects(objects: _Objects, reach: float) -> Flags:
    """(M,) bool: the objects whose box comes within ``reach`` metres of another object's of
    their scene at the input poses (``frame0``, ``origin0``)."""
    wanted = np.zeros(objects.sizes.shape[0], dtype=np.bool_)
    for b in range(objects.object_of.shape[0]):
        slots = objects.object_of[b]
        for si in range(slots.shape[0]):
            i = slots[si]
            for sj in range(si + 1, slots.shape[0]):
                j = slots[sj]
                if i < 0 or j < 0:
                    continue
                gap = _box_gap(objects.frame0[i], objects.origin0[i], objects.sizes[i],
                               objects.frame0[j], objects.origin0[j], objects.sizes[j])  # fmt: skip
                if gap < reach:
                    wanted[i] = wanted[j] = True
    return wanted


@_jit()
def _boxes_meet(i: int, j: int, objects: _Objects, loop: _Loop) -> bool:
    """Whether the boxes of i and j meet at the current poses: where they do not, no sample of
    i lies inside j (so i's samples are not needed for the pair)."""
    gap = _box_gap(loop.frame[i], loop.origin[i], objects.sizes[i],
                   loop.frame[j], loop.origin[j], objects.sizes[j])  # fmt: skip
    return gap <= _PATCH_SLACK


@_jit()
def _add(
    m: int,
    g0: float,
    g1: float,
    g2: float,
    h00: float,
    h01: float,
    h02: float,
    h11: float,
    h12: float,
    h22: float,
    gradient: F64,
    hessian: F64,
) -> None:
    """Add one pair's Σ r J (g) and Σ J Jᵀ (h, upper triangle) to object m's rows of
    ``gradient`` (M, 3) and ``hessian`` (M, 3, 3)."""
    gradient[m, 0] += g0
    gradient[m, 1] += g1
    gradient[m, 2] += g2
    hessian[m, 0, 0] += h00
    hessian[m, 0, 1] += h01
    hessian[m, 0, 2] += h02
    hessian[m, 1, 1] += h11
    hessian[m, 1, 2] += h12
    hessian[m, 2, 2] += h22


@_jit()
def _patch_near(
    patch: F64,
    ri: F64,
    ti: F64,
    rj: F64,
    tj: F64,
    turn: tuple[float, float, float, float, float],
    shape: F64,
    kx: float,
    ky: float,
) -> bool:
    """Whether a patch of i may hold a sample in j's box (and ellipse, where kx, ky > 0):
    ``surface_entries``' test of its (10,) row's sphere (centre, radius), then that of its box
    (centre, half-sizes, i's frame) turned into j's frame by ``turn`` (R_jᵀ R_i), widened by
    :data:`_PATCH_SLACK` so that rounding drops no sample."""
    a0, a1, a2 = shape[_A], shape[_A + 1], shape[_A + 2]
    w0 = ri[0, 0] * patch[0] + ri[0, 1] * patch[1] + ti[0] - tj[0]
    w1 = ri[1, 0] * patch[0] + ri[1, 1] * patch[1] + ti[1] - tj[1]
    w2 = ri[2, 2] * patch[2] + ti[2] - tj[2]
    reach = patch[3]
    if not abs(rj[2, 2] * w2) <= a2 + reach:
        return False
    if not abs(rj[0, 0] * w0 + rj[1, 0] * w1) <= a0 + reach:
        return False
    if not abs(rj[0, 1] * w0 + rj[1, 1] * w1) <= a1 + reach:
        return False
    w0 = ri[0, 0] * patch[4] + ri[0, 1] * patch[5] + ti[0] - tj[0]
    w1 = ri[1, 0] * patch[4] + ri[1, 1] * patch[5] + ti[1] - tj[1]
    w2 = ri[2, 2] * patch[6] + ti[2] - tj[2]
    h0, h1, h2 = patch[7], patch[8], patch[9]
    # The distances by which the box clears j's box along each axis (≤ 0: it does not).
    g2 = abs(rj[2, 2] * w2) - abs(turn[4]) * h2 - _PATCH_SLACK
    g0 = abs(rj[0, 0] * w0 + rj[1, 0] * w1) - (abs(turn[0]) * h0 + abs(turn[1]) * h1)
    g1 = abs(rj[0, 1] * w0 + rj[1, 1] * w1) - (abs(turn[2]) * h0 + abs(turn[3]) * h1)
    g0, g1 = g0 - _PATCH_SLACK, g1 - _PATCH_SLACK
    if g2 > a2 or g0 > a0 or g1 > a1:
        return False
    g0, g1 = max(g0, 0.0), max(g1, 0.0)
    return not g0 * g0 * kx + g1 * g1 * ky > _ELLIPSE


@_jit()
def _pair(
    i: int,
    j: int,
    objects: _Objects,
    samples: _Samples,
    loop: _Loop,
    normalized: bool,
    margin: float,
    hessian: F64,
    stride: int,
) -> float:
    """The samples of i inside j: returns their deepest δ (metres) and adds their terms of the
    normal equations to ``loop.gradient`` (M, 3) and ``hessian`` (M, 3, 3), rows i and j.
    ``stride`` > 1: i's coarse samples alone (``refinement.coarse_samples``).

    Upright frames have R[0:2, 2] = R[2, 0:2] = 0: those products are left out (adding ±0
    changes no sum), the rest is ``refinement._in_frame`` and ``surface_entries``' order.
    """
    ri, rj = loop.frame[i], loop.frame[j]
    ti, tj = loop.origin[i], loop.origin[j]
    shape = objects.shape[j]
    a0, a1, a2 = shape[_A], shape[_A + 1], shape[_A + 2]
    # A footprint with e2 ≥ 1 lies inside its ellipse (|u|^(2/e2) ≥ u² for |u| ≤ 1): samples
    # outside the ellipse by more than rounding have log f > 0 and are skipped before δ.
    wide = objects.exponents[j, 1] >= 1
    kx, ky = (1 / (a0 * a0), 1 / (a1 * a1)) if wide else (0.0, 0.0)
    # Σ r J and Σ J Jᵀ (upper triangle) of i and of j over the pair's samples.
    gi0 = gi1 = gi2 = hi00 = hi01 = hi02 = hi11 = hi12 = hi22 = 0.0
    gj0 = gj1 = gj2 = hj00 = hj01 = hj02 = hj11 = hj12 = hj22 = 0.0
    deepest = 0.0
    k = samples.shape_of[i]
    grid, faces, blocks = samples.grids[k], samples.faces[k], samples.blocks[k]
    patches, size = samples.patches[k], objects.sizes[i]
    # R_jᵀ R_i (its planar block and zz), which turns a patch's half-sizes into j's frame.
    turn = (
        rj[0, 0] * ri[0, 0] + rj[1, 0] * ri[1, 0],
        rj[0, 0] * ri[0, 1] + rj[1, 0] * ri[1, 1],
        rj[0, 1] * ri[0, 0] + rj[1, 1] * ri[1, 0],
        rj[0, 1] * ri[0, 1] + rj[1, 1] * ri[1, 1],
        rj[2, 2] * ri[2, 2],
    )
    for patch in range(patches.shape[0]):
        if not _patch_near(patches[patch], ri, ti, rj, tj, turn, shape, kx, ky):
            continue
        at = face_grid(faces, size, blocks[patch, 0])
        first_u, first_v = blocks[patch, 1], blocks[patch, 2]
        for iu in range(first_u, min(first_u + PATCH, at.nu)):
            if iu % stride != 0 and iu != at.nu - 1:  # refinement.coarse_samples
                continue
            for iv in range(first_v, min(first_v + PATCH, at.nv)):
                if iv % stride != 0 and iv != at.nv - 1:
                    continue
                p0, p1, p2 = sample_point(grid, at, iu, iv)
                # R_i p + t_i − t_j as (R_i p + t_i) − t_j, then R_jᵀ of it.
                w2 = (ri[2, 2] * p2 + ti[2]) - tj[2]
                qz = rj[2, 2] * w2
                if not abs(qz) <= a2:
                    continue
                w0 = (ri[0, 0] * p0 + ri[0, 1] * p1 + ti[0]) - tj[0]
                w1 = (ri[1, 0] * p0 + ri[1, 1] * p1 + ti[1]) - tj[1]
                qx = rj[0, 0] * w0 + rj[1, 0] * w1
                if not abs(qx) <= a0:
                    continue
                qy = rj[0, 1] * w0 + rj[1, 1] * w1
                if not abs(qy) <= a1 or qx * qx * kx + qy * qy * ky > _ELLIPSE:
                    continue
                depth, dx, dy, _ = point_depth(
                    planar_terms(qx, qy, planar_logs(qx, qy, shape), shape), qz, shape, normalized
                )
                if not depth > 0:
                    continue
                deepest = max(deepest, depth)
                # World gradient G = R_j ∂δ/∂q, and the sample in the world, w = R_j q + t_j.
                big_x = rj[0, 0] * dx + rj[0, 1] * dy
                big_y = rj[1, 0] * dx + rj[1, 1] * dy
                world_x = rj[0, 0] * qx + rj[0, 1] * qy + tj[0]
                world_y = rj[1, 0] * qx + rj[1, 1] * qy + tj[1]
                turn_i = big_y * (world_x - ti[0]) - big_x * (world_y - ti[1])
                turn_j = big_y * (world_x - tj[0]) - big_x * (world_y - tj[1])
                r = depth + margin
                gi0 += r * big_x
                gi1 += r * big_y
                gi2 += r * turn_i
                hi00 += big_x * big_x
                hi01 += big_x * big_y
                hi02 += big_x * turn_i
                hi11 += big_y * big_y
                hi12 += big_y * turn_i
                hi22 += turn_i * turn_i
                # J_j = −(G_x, G_y, turn_j): its products with itself keep their sign.
                gj0 -= r * big_x
                gj1 -= r * big_y
                gj2 -= r * turn_j
                hj00 += big_x * big_x
                hj01 += big_x * big_y
                hj02 += big_x * turn_j
                hj11 += big_y * big_y
                hj12 += big_y * turn_j
                hj22 += turn_j * turn_j
    _add(i, gi0, gi1, gi2, hi00, hi01, hi02, hi11, hi12, hi22, loop.gradient, hessian)
    _add(j, gj0, gj1, gj2, hj00, hj01, hj02, hj11, hj12, hj22, loop.gradient, hessian)
    return deepest


@_jit()
def _evaluate_scene(
    b: int,
    objects: _Objects,
    samples: _Samples,
    loop: _Loop,
    normalized: bool,
    margin: float,
    hessian: F64,
    stride: int,
) -> float:
    """Scene b at the poses ``loop.frame``, ``loop.origin``: returns its deepest δ (metres) and
    writes its objects' Σ r J into ``loop.gradient`` (M, 3) and Σ J Jᵀ (upper triangle) into
    ``hessian`` (M, 3, 3); on the coarse samples alone where ``stride`` > 1."""
    slots = objects.object_of[b]
    for m in slots:
        if m >= 0:
            loop.gradient[m] = 0.0
            hessian[m] = 0.0
    deepest = 0.0
    for si in range(slots.shape[0]):
        i = slots[si]
        if i < 0:
            continue
        for sj in range(slots.shape[0]):
            j = slots[sj]
            if j < 0 or sj == si:
                continue
            dx = loop.origin[i, 0] - loop.origin[j, 0]
            dy = loop.origin[i, 1] - loop.origin[j, 1]
            dz = loop.origin[i, 2] - loop.origin[j, 2]
            if not math.sqrt(dx * dx + dy * dy + dz * dz) < objects.radius[i] + objects.radius[j]:
                continue
            if not _boxes_meet(i, j, objects, loop):
                continue  # no sample of i lies inside j
            if samples.shape_of[i] < 0:  # i was not sampled: far from the others at the start
                samples.missing[b] = True
                return deepest
            pair = _pair(i, j, objects, samples, loop, normalized, margin, hessian, stride)
            deepest = max(deepest, pair)
    return deepest


@_jit()
def _capped(x: float, y: float, cap: float) -> tuple[float, float]:
    """(x, y) scaled down to norm ``cap`` (``refinement._cap``); unchanged when cap ≤ 0."""
    if cap <= 0:
        return x, y
    scale = cap / max(math.sqrt(x * x + y * y), cap)
    return x * scale, y * scale


@_jit()
def _step(m: int, objects: _Objects, settings: _SurfaceSettings, loop: _Loop, hessian: F64) -> None:
    """Object m's damped Gauss–Newton step (see the module docstring), when tr H_m > 0.

    The 3 × 3 system is solved by Cholesky (S H S is a Gram matrix, the damping makes it
    positive definite), where torch solves it by LU: the two differ by rounding only.
    """
    h, g = hessian[m], loop.gradient[m]
    if not (h[0, 0] + h[1, 1]) + h[2, 2] > 0:
        return  # no sample of m is inside another object, nor of another inside m
    s = 1 / objects.radius[m]  # the yaw column's scale: its arms are metres
    a00, a01, a02 = h[0, 0], h[0, 1], h[0, 2] * s
    a11, a12, a22 = h[1, 1], h[1, 2] * s, h[2, 2] * s * s
    damping = 1e-3 * max((a00 + a11) + a22, 1e-12)
    a00 += damping * settings.weight_xy
    a11 += damping * settings.weight_xy
    a22 += damping * settings.weight_yaw
    l00 = math.sqrt(a00)
    l10, l20 = a01 / l00, a02 / l00
    l11 = math.sqrt(a11 - l10 * l10)
    l21 = (a12 - l20 * l10) / l11
    l22 = math.sqrt(a22 - l20 * l20 - l21 * l21)
    y0 = g[0] / l00
    y1 = (g[1] - l10 * y0) / l11
    y2 = (g[2] * s - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    step_x, step_y = _capped(-0.5 * x0, -0.5 * x1, settings.cap_xy)
    step_yaw, _ = _capped(-0.5 * x2 * s, 0.0, settings.cap_yaw)
    loop.xy[m, 0] += step_x
    loop.xy[m, 1] += step_y
    loop.yaw[m] += step_yaw


@_jit()
def _separate_scene(
    b: int,
    objects: _Objects,
    samples: _Samples,
    settings: _SurfaceSettings,
    loop: _Loop,
    hessian: F64,
) -> None:
    """Scene b's loop (``refinement.separate``'s, for one scene, coarse to fine);
    ``loop.converged``: separated."""
    slots = objects.object_of[b]
    tolerance = settings.tolerance[b]
    margin = MARGIN_SHARE * tolerance
    stride, normalized = settings.coarse_stride, settings.normalized
    for step in range(settings.iterations + 1):
        if settings.stop[0]:
            return
        for m in slots:
            if m >= 0:
                _pose(m, objects, loop.xy, loop.yaw, loop.frame, loop.origin)
        deepest = _evaluate_scene(b, objects, samples, loop, normalized, margin, hessian, stride)
        if stride > 1 and not deepest > tolerance:  # every sample from here, these poses first
            stride = 1
            deepest = _evaluate_scene(b, objects, samples, loop, normalized, margin, hessian, 1)
        if samples.missing[b]:
            return  # the caller samples every object and runs the call again
        loop.depth[b] = deepest
        if step == 0:
            loop.initial_depth[b] = deepest
        if not deepest > tolerance:
            loop.converged[b] = True
            return
        if step == settings.iterations:
            return
        loop.iterations[b] += 1
        for m in slots:
            if m >= 0:
                _step(m, objects, settings, loop, hessian)


@_jit()
def _separate_every_scene(
    objects: _Objects,
    grids: Any,
    faces: Any,
    blocks: Any,
    patches: Any,
    shape_of: I64,
    missing: Flags,
    settings: _SurfaceSettings,
    loop: _Loop,
    hessian: F64,
    parallel: bool,
) -> None:
    """:func:`_separate_scene` of every scene, one after the other or in parallel (scenes touch
    disjoint rows).

    The entry point takes the samples' fields one by one (``*samples``) and makes the named
    tuple here: a named tuple holding numba lists is typed field by field in Python on every
    call (~30 µs), each list alone in the dispatcher's C code (~1 µs); and here, not in the
    parallel loop's function, whose outlined body cannot name the class."""
    samples = _Samples(grids, faces, blocks, patches, shape_of, missing)
    if parallel:
        _separate_scenes_in_parallel(objects, samples, settings, loop, hessian)
        return
    for b in range(objects.object_of.shape[0]):
        _separate_scene(b, objects, samples, settings, loop, hessian)


@_jit(parallel=True)
def _separate_scenes_in_parallel(
    objects: _Objects, samples: _Samples, settings: _SurfaceSettings, loop: _Loop, hessian: F64
) -> None:
    for b in numba.prange(objects.object_of.shape[0]):
        _separate_scene(b, objects, samples, settings, loop, hessian)


@_jit()
def _append_shape(
    grids: Any, faces: Any, blocks: Any, patches: Any, size: F64, exponents: F64, spacing: float
) -> None:
    """Sample one shape and append its arrays to the library's lists (appending to a numba
    list from the interpreter costs ~0.06 ms per array, here next to nothing)."""
    grid, table, block, rows = shape_grid(size, exponents, spacing)
    grids.append(grid)
    faces.append(table)
    blocks.append(block)
    patches.append(rows)


@_jit()
def _append_shapes(
    grids: Any, faces: Any, blocks: Any, patches: Any, sizes: F64, exponents: F64, spacing: float
) -> None:
    """:func:`_append_shape` of K shapes of (K, 3) sizes and (K, 2) exponents, in order."""
    for k in range(sizes.shape[0]):
        _append_shape(grids, faces, blocks, patches, sizes[k], exponents[k], spacing)


@_jit()
def _extend(lists: Any, more: Any) -> None:
    """Append the arrays of the four lists ``more`` to those of ``lists`` (in nopython code,
    where an append costs next to nothing)."""
    for k in range(len(more[0])):
        lists[0].append(more[0][k])
        lists[1].append(more[1][k])
        lists[2].append(more[2][k])
        lists[3].append(more[3][k])


#: From this many new shapes in one call on, they are sampled by several threads (the sampling
#: is compiled without the GIL; a shape costs ~0.1 ms, a thread hand-off ~0.05 ms).
PARALLEL_MIN_SHAPES = 8

_SAMPLERS: ThreadPoolExecutor | None = None


def _empty_lists() -> tuple[Any, Any, Any, Any]:
    return (
        List.empty_list(numba.types.float64[::1]),
        List.empty_list(numba.types.int64[:, ::1]),
        List.empty_list(numba.types.int64[:, ::1]),
        List.empty_list(numba.types.float64[:, ::1]),
    )


def _sample_shapes(
    lists: tuple[Any, Any, Any, Any], sizes: F64, exponents: F64, spacing: float
) -> None:
    """Append the samples of K shapes ((K, 3) sizes, (K, 2) exponents) to ``lists``, in order:
    in numba's thread count of contiguous chunks at once from :data:`PARALLEL_MIN_SHAPES` on."""
    global _SAMPLERS
    threads = numba.get_num_threads()
    if sizes.shape[0] < PARALLEL_MIN_SHAPES or threads < 2:
        _append_shapes(*lists, sizes, exponents, spacing)
        return
    if _SAMPLERS is None:
        _SAMPLERS = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="sqpd-sampling")
    chunks = np.array_split(np.arange(sizes.shape[0]), threads)
    parts = [_empty_lists() for _ in chunks]
    done = [
        _SAMPLERS.submit(_append_shapes, *part, sizes[chunk], exponents[chunk], spacing)
        for part, chunk in zip(parts, chunks, strict=True)
    ]
    for part, future in zip(parts, done, strict=True):
        future.result()
        _extend(lists, part)


class _Library:
    """The samples of the shapes seen so far, kept for the kernel as numba lists of arrays.

    A shape's samples are those of :func:`~sqpd.models.refinement.surface_samples` (the torch
    reference), kept in the compact form of :func:`~sqpd.models.sampling_kernel.shape_grid`
    (made in compiled code, with a box around each patch's samples for a second cull; the
    kernel makes each sample from it when its patch passes the culls). Up to :attr:`LIMIT`
    shapes are kept between calls (~50 kB each at 2 mm, so ~0.1 GB at most; the R path brings
    new sizes with every cloud); past that the library starts afresh. The limit holds a batch
    of 512 four-object scenes, so a batch seen again is not resampled.
    """

    LIMIT = 2048

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.index: dict[tuple[float, ...], int] = {}
        self._lists: tuple[Any, Any, Any, Any] | None = None  # made on first use (~0.3 s)

    def _reset(self) -> None:
        self.index = {}
        self._lists = _empty_lists()

    def samples(
        self, sizes: F64, exponents: F64, spacing: float, scenes: int, wanted: Flags | None = None
    ) -> _Samples:
        """The samples of M objects of (M, 3) sizes and (M, 2) exponents, ``spacing`` apart,
        of the objects ``wanted`` ((M,) bool; None: all) in ``scenes`` scenes."""
        keys = [(*a, *e, spacing) for a, e in zip(sizes.tolist(), exponents.tolist(), strict=True)]
        chosen = range(len(keys)) if wanted is None else np.flatnonzero(wanted).tolist()
        with self._lock:
            unseen = {keys[m] for m in chosen} - self.index.keys()
            if self._lists is None or len(self.index) + len(unseen) > self.LIMIT:
                self._reset()
            # The first object of each new shape (a key is (a1, a2, a3, e1, e2, spacing)).
            first = {keys[m]: m for m in reversed(chosen) if keys[m] not in self.index}
            assert self._lists is not None
            if first:
                new = np.array(sorted(first.values()), dtype=np.int64)
                _sample_shapes(self._lists, sizes[new], exponents[new], spacing)
                for m in new.tolist():
                    self.index[keys[m]] = len(self.index)
            shape_of = np.full(len(keys), -1, dtype=np.int64)
            for m in chosen:
                shape_of[m] = self.index[keys[m]]
            # The lists of this moment: a later reset makes new ones, these stay as they are.
            return _Samples(*self._lists, shape_of, np.zeros(scenes, dtype=np.bool_))


_LIBRARY = _Library()

_T = TypeVar("_T")


def with_samples(objects: _Objects, spacing: float, run: Callable[[_Samples], _T]) -> _T:
    """``run(samples)`` on the samples of the objects whose boxes come within
    :data:`SAMPLE_REACH` of another's at the input poses, and, if a scene stopped for want of
    another object's samples, again on every object's samples (``run`` makes its own state)."""
    scenes = objects.object_of.shape[0]
    wanted = _sampled_objects(objects, SAMPLE_REACH)
    samples = _LIBRARY.samples(objects.sizes, objects.exponents, spacing, scenes, wanted)
    result = run(samples)
    if samples.missing.any():
        result = run(_LIBRARY.samples(objects.sizes, objects.exponents, spacing, scenes))
    return result


def surface_settings(
    tolerance: Tensor,
    *,
    distance: Distance,
    iterations: int,
    balance: float,
    max_translation_step: float | None,
    max_rotation_step: float | None,
    stop: Flags | None = None,
    coarse_stride: int = COARSE_STRIDE,
) -> _SurfaceSettings:
    """The separation's settings (arguments as for :func:`separate_upright`)."""
    return _SurfaceSettings(
        normalized=distance == "normalized",
        tolerance=np.ascontiguousarray(tolerance.detach().numpy(), dtype=np.float64),
        weight_xy=1 / (1 + balance),
        weight_yaw=1 / (1 - balance),
        cap_xy=float(max_translation_step or -1.0),
        cap_yaw=float(max_rotation_step or -1.0),
        iterations=int(iterations),
        stop=np.zeros(1, dtype=np.bool_) if stop is None else stop,
        coarse_stride=int(coarse_stride),
    )


def separate_upright(
    scene: SceneBatch,
    tolerance: Tensor,
    *,
    distance: Distance = "normalized",
    spacing: float = SURFACE_SPACING,
    iterations: int = 30,
    balance: float = 0.0,
    max_translation_step: float | None = 0.005,
    max_rotation_step: float | None = 0.2,
    stop: Flags | None = None,
    upright_snap: float = UPRIGHT_SNAP,
    coarse_stride: int = COARSE_STRIDE,
) -> Separation | None:
    """:func:`~sqpd.models.refinement.separate`, compiled, for scenes whose objects are upright.

    Args:
        scene: B scenes of up to N objects, world frame (metres; quaternions x, y, z, w), of
            any float dtype: the loop runs in float64, its results are returned in the scene's
            dtype.
        tolerance: (B,) deepest penetration accepted per scene, metres.
        distance, spacing, iterations, balance, max_translation_step, max_rotation_step,
            coarse_stride: as for :func:`~sqpd.models.refinement.separate`.
        stop: a (1,) bool stop flag (:func:`sqpd.models.deadline.flag_of`): once another
            thread sets it the loop ends before its next step and the result is partial (the
            caller checks the flag and drops it). None: never stops early.
        upright_snap: metres: objects tilted by θ with θ ‖a‖ ≤ this are separated upright
            (``RepulsionConfig.upright_snap``); the answer's offsets are the same for any tilt.

    Returns:
        What ``separate`` returns, up to float rounding (in float32 scenes the torch path
        rounds to float32 at every step, this loop does not), or None when an object is tilted
        (its z-axis is not ±e_z) by more than ``upright_snap`` allows: the caller then takes
        the torch path. A shape's samples are
        made the first time it is seen (:class:`_Library`).
    """
    b = scene.num_scenes
    if tuple(tolerance.shape) != (b,):
        raise ValueError(f"tolerance must have shape ({b},), got {tuple(tolerance.shape)}")
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    packed = _pack(scene, _NO_VOXELS, upright_snap)
    if packed is None:
        return None
    objects = packed.objects
    settings = surface_settings(
        tolerance,
        distance=distance,
        iterations=iterations,
        balance=balance,
        max_translation_step=max_translation_step,
        max_rotation_step=max_rotation_step,
        stop=stop,
        coarse_stride=coarse_stride,
    )
    m = packed.scene.shape[0]
    parallel = b >= PARALLEL_MIN_SCENES and numba.get_num_threads() > 1

    def run(samples: _Samples) -> _Loop:
        loop, hessian = _new_loop(m, b), np.empty((m, 3, 3))
        _separate_every_scene(objects, *samples, settings, loop, hessian, parallel)
        return loop

    loop = with_samples(objects, float(spacing), run)

    def out(values: F64) -> Tensor:
        return torch.from_numpy(values).to(scene.dtype)

    return Separation(
        xy=out(loop.xy),
        yaw=out(loop.yaw),
        iterations=torch.from_numpy(loop.iterations),
        separated=torch.from_numpy(loop.converged),
        depth=out(loop.depth),
        initial_depth=out(loop.initial_depth),
    )
