"""The penetration measurement of :func:`~sqpd.models.penetration.measure_penetration` as compiled
scalar code (numba), for scenes whose objects are all upright.

The torch measurement lists every (pair, voxel) entry near the other object and tests each one:
some 40 000 entries for a 4-object scene at 2 mm, 20–60 ms on one thread. This module measures the
same figures for upright scenes (z-axis ±e_z, :func:`~sqpd.models.columns.upright_objects`) in
float64 scalar loops, column by column, without listing the voxels inside:

- ``ratio`` (B, N): per object i, the number of its voxels (those of
  :func:`~sqpd.models.geometry.voxelize_batch`, laid out as ``geometry._column_layout`` lays
  them) whose centre lies inside any other object (``log f < 0``, the test of
  :func:`~sqpd.models.penetration.inside_entries`), over its voxel count;
- ``max_depth`` (B, N): the deepest δ_p (:func:`~sqpd.models.penetration.entry_depths`) of the
  object's voxels inside another object, or of another object's voxels inside it.

The count. Seen from j, column (ix, iy) of i is the vertical line ``q = base + z (0, 0, s)``
(``s = ±1``: R_jᵀ R_i e_z), its voxels ``z_k = (k − n + 1/2) d``, 0 ≤ k < 2n. For a fixed
(q_x, q_y), ``log f = logaddexp(T_xy, (2/e1) log(|q_z| / a3))`` rises with |q_z|, so the voxels
inside j form one run of consecutive k: the ks with ``|q_z| < h``,
``h = a3 (1 − e^T_xy)^(e1/2)`` (eq. 2.1.2 solved for z). The kernel estimates the run from h,
then settles both ends with the exact per-voxel test (the arithmetic of ``inside_entries``):
it walks each end until the test flips, so the run is exactly the voxels the test puts inside
(about four tests per column whatever the column's length). The computed test can depart
from the monotone trend only for a voxel whose ``log f`` is within a few ulps of 0; along a
column neighbouring voxels differ in ``log f`` by about d/(2 a3) or more (1e-2 at 2 mm), so only
the voxel at an end of the run can be such a voxel, and it is tested itself: the run is the
per-voxel result, not an approximation of it. A voxel
inside two objects is counted once: the runs of one column of i against its partners j are
merged (a union of at most N − 1 intervals of k) before counting. The denominator is Σ 2n over
the object's columns, which is ``VoxelGrid.voxel_counts()``.

The culls (each keeps a superset of the voxels inside, then the test decides): pairs whose
bounding spheres (radius ‖a‖) do not overlap are skipped (``FlatObjects.candidate_pairs``);
a pair visits the columns of i centred in the bounding rectangle of j's inflated footprint
(``columns.upright_candidates``); a column whose centre is outside j's box (|q_x| ≥ a1 or
|q_y| ≥ a2) or outside j's footprint (``T_xy ≥ 0``) has no voxel inside: ``log f ≥ T_xy``.

The depth. Every voxel inside has a depth, but only the deepest per object is reported, so the
kernel keeps, per inside run, an upper bound of its voxels' depths and evaluates a run's voxels
(:func:`~sqpd.models.depth_kernel.inside_depth`, the arithmetic of ``entry_depths``) only while
the bound exceeds what both objects of the pair already have — runs in descending order of their
bound. The bounds are rigorous: the normalised depth is capped by its box term ``min_k (a_k −
|q_k|)`` (exactly, the cap is a ``min`` in the same arithmetic); the radial depth ``‖q‖/F −
‖q‖`` by the ray's exit from j's box (``‖q‖ min_k a_k/|q_k| − ‖q‖``) and by its bounding sphere
(``‖a‖ − ‖q‖``), inflated by 1e-9 relative, far above the ~1e-13 relative rounding of the
surface radius. A voxel skipped is one whose depth cannot raise either maximum, so ``max_depth``
is the maximum over every voxel inside.

The packing (``repulsion_kernel._pack``), the column layout, the culls and the per-voxel
arithmetic are those of :mod:`sqpd.models.repulsion_kernel`: its
:func:`~sqpd.models.repulsion_kernel.lay_out` lays the objects out (once per distinct shape
of a call: the scenes a request measures, before and after its push, share their shapes),
:func:`~sqpd.models.repulsion_kernel.footprint_columns` is the column
range both kernels share, and the per-column and per-voxel arithmetic is that of
:mod:`sqpd.models.depth_kernel` (``column_base``, ``planar_terms``, ``voxel_log_f``,
``inside_depth``), the one implementation all three kernels use.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numba
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.columns import _A, _HALF_E1
from sqpd.models.configs import UPRIGHT_SNAP, Distance
from sqpd.models.depth_kernel import (
    F64,
    I64,
    PlanarTerms,
    _jit,
    column_base,
    inside_depth,
    planar_logs,
    planar_terms,
    voxel_log_f,
)
from sqpd.models.geometry import _COORD_EPS
from sqpd.models.penetration import PenetrationReport
from sqpd.models.repulsion_kernel import _Objects, _pack, footprint_columns, lay_out
from sqpd.models.scene import SceneBatch

#: From this many scenes on (and with more than one numba thread) a batch runs in parallel over
#: scenes; smaller ones take the serial variant, which has no thread launch to pay.
PARALLEL_MIN_SCENES = 16

#: Relative inflation of the radial depth's bounds (the rounding of the computed surface radius
#: is ~1e-13 relative), and an absolute one, metres.
_BOUND_SLACK = 1e-9
_BOUND_FLOOR = 1e-15

# Columns of the float record of an inside run (see _measure_object): its column's base and
# axis, its depth bound, then the column's PlanarTerms.
_BASE_Z, _AXIS, _BOUND, _PLANAR = range(4)
_FLOATS = _PLANAR + len(PlanarTerms._fields)
# … and of its integer record: the partner j, the run's first and last k, the column's n.
_J, _LO, _HI, _LAYERS = range(4)


@_jit()
def _inside(
    k: int, n: int, d: float, base_z: float, axis: float, term_xy: float, shape: F64
) -> bool:
    """Whether voxel k of a column with n layers lies inside j: the voxel centre
    ``base + z_k (0, 0, axis)`` (``z_k = (k − n + 1/2) d``, as ``points_in_penetrated_frame``
    computes it) has ``log f < 0``."""
    qz = base_z + ((k - n + 0.5) * d) * axis
    return voxel_log_f(qz, term_xy, shape)[2] < 0


@_jit()
def inside_run(
    n: int, d: float, base_z: float, axis: float, term_xy: float, shape: F64
) -> tuple[int, int]:
    """The voxels of a column (n layers, base and axis ±1 in j's frame, metres) inside j, as
    one run of k: (first, last), last < first when there is none.

    The run is estimated from ``|q_z| < h`` and its ends are settled by the exact test
    :func:`_inside` (see the module docstring). Needs ``T_xy < 0`` (the column is inside j's
    footprint).
    """
    top = 2 * n - 1
    offset = n - 0.5
    height = shape[_A + 2] * (-math.expm1(term_xy)) ** shape[_HALF_E1]
    step = axis * d
    low, high = (-height - base_z) / step, (height - base_z) / step
    if step < 0:
        low, high = high, low
    first = min(max(np.ceil(low + offset), 0.0), float(top))
    last = max(min(np.floor(high + offset), float(top)), 0.0)
    lo, hi = int(first), int(last)
    if np.ceil(low + offset) > np.floor(high + offset):
        # No centre estimated inside: try the one nearest j's mid-plane (the lowest |q_z|).
        centre = min(max(np.floor(-base_z / step + offset + 0.5), 0.0), float(top))
        lo = hi = int(centre)
    while lo <= hi and not _inside(lo, n, d, base_z, axis, term_xy, shape):
        lo += 1
    if lo > hi:
        return 0, -1
    while lo > 0 and _inside(lo - 1, n, d, base_z, axis, term_xy, shape):
        lo -= 1
    while not _inside(hi, n, d, base_z, axis, term_xy, shape):
        hi -= 1
    while hi < top and _inside(hi + 1, n, d, base_z, axis, term_xy, shape):
        hi += 1
    return lo, hi


@_jit()
def _union_count(lo: I64, hi: I64, count: int) -> int:
    """The number of integers in the union of the runs [lo[r], hi[r]], r < count (sorts them in
    place by their first element)."""
    for r in range(1, count):  # insertion sort: count ≤ N − 1
        a, b = lo[r], hi[r]
        s = r - 1
        while s >= 0 and lo[s] > a:
            lo[s + 1], hi[s + 1] = lo[s], hi[s]
            s -= 1
        lo[s + 1], hi[s + 1] = a, b
    total = 0
    end = -1  # the last k counted so far
    for r in range(count):
        start = max(lo[r], end + 1)
        if hi[r] >= start:
            total += hi[r] - start + 1
            end = hi[r]
    return total


@_jit()
def _radial_bound(norm: float, cx: float, cy: float, cz: float, shape: F64, radius: float) -> float:
    """An upper bound (metres) of the radial depth ``‖c‖/F − ‖c‖`` of a voxel with ‖c‖ = norm
    inside j: the surface point on the ray lies in j's box ``|x_k| ≤ a_k`` (so it is at most
    ``‖c‖ min_k a_k / c_k`` from the centre) and in its bounding sphere ``‖a‖`` (radius)."""
    exit_: float = min(shape[_A] / cx, shape[_A + 1] / cy, shape[_A + 2] / cz)
    reach = min(norm * exit_, radius)
    return (reach - norm) * (1 + _BOUND_SLACK) + _BOUND_FLOOR


@_jit()
def _measure_object(
    i: int,
    b: int,
    objects: _Objects,
    d: float,
    normalized: bool,
    hits: I64,
    deepest: F64,
) -> None:
    """Object i of scene b: its voxels inside any other object (``hits[i]``) and the depths of
    its voxels inside others into ``deepest`` (M,) (both ends of each pair)."""
    slots = objects.object_of[b]
    frame, origin, shape_of = objects.frame0, objects.origin0, objects.shape
    ri, ti = frame[i], origin[i]
    hx, hy = objects.half[i, 0], objects.half[i, 1]
    # The partners j of i (sphere overlap) and their rectangles of i's columns.
    partners = np.empty(slots.shape[0], dtype=np.int64)
    rects = np.empty((slots.shape[0], 4), dtype=np.int64)
    count = 0
    capacity = 0
    for j in slots:
        if j < 0 or j == i:
            continue
        dx, dy, dz = ti[0] - origin[j, 0], ti[1] - origin[j, 1], ti[2] - origin[j, 2]
        if not math.sqrt(dx * dx + dy * dy + dz * dz) < objects.radius[i] + objects.radius[j]:
            continue
        vx, vy = origin[j, 0] - ti[0], origin[j, 1] - ti[1]
        fx, lx, fy, ly = footprint_columns(ri, frame[j], vx, vy, objects.reach[j], hx, hy, d)
        if lx < fx or ly < fy:
            continue
        partners[count] = j
        rects[count, 0], rects[count, 1], rects[count, 2], rects[count, 3] = fx, lx, fy, ly
        capacity += (lx - fx + 1) * (ly - fy + 1)
        count += 1
    if count == 0:
        return
    ux0, ux1 = rects[0, 0], rects[0, 1]
    uy0, uy1 = rects[0, 2], rects[0, 3]
    for p in range(1, count):
        ux0, ux1 = min(ux0, rects[p, 0]), max(ux1, rects[p, 1])
        uy0, uy1 = min(uy0, rects[p, 2]), max(uy1, rects[p, 3])

    # Pass 1: the inside runs of every column against every partner; their union is counted.
    floats = np.empty((capacity, _FLOATS))
    ints = np.empty((capacity, 4), dtype=np.int64)
    runs = 0
    run_lo = np.empty(count, dtype=np.int64)
    run_hi = np.empty(count, dtype=np.int64)
    layers, first = objects.layers, objects.first[i]
    for ix in range(ux0, ux1 + 1):
        for iy in range(uy0, uy1 + 1):
            n = layers[first + ix * 2 * hy + iy]
            if n == 0:
                continue
            x, y = (ix - (hx - 0.5)) * d, (iy - (hy - 0.5)) * d
            found = 0
            for p in range(count):
                if not (rects[p, 0] <= ix <= rects[p, 1] and rects[p, 2] <= iy <= rects[p, 3]):
                    continue
                j = partners[p]
                rj, shape = frame[j], shape_of[j]
                qx, qy, base_z = column_base(ri, rj, ti, origin[j], x, y)
                if not (abs(qx) < shape[_A] and abs(qy) < shape[_A + 1]):
                    continue  # outside j's box: log(c/a) ≥ 0, so log f ≥ 0
                xy = planar_terms(qx, qy, planar_logs(qx, qy, shape), shape)
                if not xy.term_xy < 0:
                    continue  # outside j's footprint: log f ≥ T_xy ≥ 0
                # R_jᵀ R_i e_z = (0, 0, r_j[2, 2] r_i[2, 2]) for upright objects.
                axis = rj[0, 2] * ri[0, 2] + rj[1, 2] * ri[1, 2] + rj[2, 2] * ri[2, 2]
                lo, hi = inside_run(n, d, base_z, axis, xy.term_xy, shape)
                if hi < lo:
                    continue
                run_lo[found], run_hi[found] = lo, hi
                found += 1
                if normalized:
                    bound = max(xy.box_xy, 0.0)
                else:
                    z_lo = base_z + ((lo - n + 0.5) * d) * axis
                    z_hi = base_z + ((hi - n + 0.5) * d) * axis
                    z_far = max(abs(z_lo), abs(z_hi), _COORD_EPS)
                    far = math.sqrt(xy.square_xy + z_far * z_far)
                    near = math.sqrt(xy.square_xy)
                    exit_ = min(shape[_A] / xy.cx, shape[_A + 1] / xy.cy)
                    reach = min(far * exit_ - far, objects.radius[j] - near)
                    bound = reach * (1 + _BOUND_SLACK) + _BOUND_FLOOR
                f = floats[runs]
                f[_BASE_Z], f[_AXIS], f[_BOUND] = base_z, axis, bound
                for t in range(len(xy)):
                    f[_PLANAR + t] = xy[t]
                ints[runs, _J], ints[runs, _LO], ints[runs, _HI] = j, lo, hi
                ints[runs, _LAYERS] = n
                runs += 1
            if found == 1:
                hits[i] += run_hi[0] - run_lo[0] + 1
            elif found > 1:
                hits[i] += _union_count(run_lo, run_hi, found)

    # Pass 2: the depths, runs in descending order of their bound, skipping every voxel whose
    # bound does not exceed what both objects of its pair already have.
    order = np.argsort(floats[:runs, _BOUND])
    for r in order[::-1]:
        f = floats[r]
        j = ints[r, _J]
        floor = min(deepest[i], deepest[j])
        if not f[_BOUND] > floor:
            continue
        shape = shape_of[j]
        n = ints[r, _LAYERS]
        base_z, axis = f[_BASE_Z], f[_AXIS]
        p = _PLANAR
        xy = PlanarTerms(
            f[p], f[p + 1], f[p + 2], f[p + 3], f[p + 4], f[p + 5], f[p + 6], f[p + 7],
            f[p + 8], f[p + 9], f[p + 10], f[p + 11], f[p + 12],
        )  # fmt: skip
        for k in range(ints[r, _LO], ints[r, _HI] + 1):
            qz = base_z + ((k - n + 0.5) * d) * axis
            if normalized:
                if not min(xy.box_xy, shape[_A + 2] - abs(qz)) > floor:
                    continue
                cz, term_z, log_f = voxel_log_f(qz, xy.term_xy, shape)
            else:
                cz = max(abs(qz), _COORD_EPS)
                norm = math.sqrt(xy.square_xy + cz * cz)
                if not _radial_bound(norm, xy.cx, xy.cy, cz, shape, objects.radius[j]) > floor:
                    continue
                cz, term_z, log_f = voxel_log_f(qz, xy.term_xy, shape)
            depth = inside_depth(xy, qz, cz, term_z, log_f, shape, normalized).depth
            if depth > deepest[i]:
                deepest[i] = depth
            if depth > deepest[j]:
                deepest[j] = depth
            floor = min(deepest[i], deepest[j])


def first_of_shape(sizes: F64, exponents: F64) -> I64:
    """(M,) per packed object the first object of its shape ((M, 3) sizes and (M, 2) exponents
    equal), itself for the first: the object whose column layout it copies."""
    first: dict[tuple[float, ...], int] = {}
    rows = np.concatenate((sizes, exponents), axis=1).tolist()
    return np.array([first.setdefault(tuple(row), m) for m, row in enumerate(rows)], np.int64)


@_jit()
def _copy_layout(m: int, source: int, objects: _Objects, voxels: I64) -> None:
    """Object m's column layers and voxel count are those of ``source``, of the same shape."""
    count = 4 * objects.half[m, 0] * objects.half[m, 1]
    to, of = objects.first[m], objects.first[source]
    objects.layers[to : to + count] = objects.layers[of : of + count]
    voxels[m] = voxels[source]


@_jit()
def _measure_scene(
    b: int, objects: _Objects, d: float, normalized: bool, hits: I64, deepest: F64
) -> None:
    """Measure each object of scene b (laid out)."""
    for m in objects.object_of[b]:
        if m >= 0:
            _measure_object(m, b, objects, d, normalized, hits, deepest)


@_jit()
def _measure_serial(
    objects: _Objects,
    d: float,
    normalized: bool,
    hits: I64,
    voxels: I64,
    deepest: F64,
    source: I64,
) -> None:
    """Lay out every object (``voxels``: (M,) their voxel counts; an object copies the layout
    of its ``source``, :func:`first_of_shape`), then :func:`_measure_scene` of every scene, one
    after the other."""
    for m in range(source.shape[0]):
        if source[m] == m:
            voxels[m] = lay_out(m, objects, d)
        else:
            _copy_layout(m, source[m], objects, voxels)
    for b in range(objects.object_of.shape[0]):
        _measure_scene(b, objects, d, normalized, hits, deepest)


@_jit(parallel=True)
def _measure_parallel(
    objects: _Objects,
    d: float,
    normalized: bool,
    hits: I64,
    voxels: I64,
    deepest: F64,
    source: I64,
) -> None:
    """:func:`_measure_serial` in parallel: the distinct shapes' layouts, the copies, then the
    scenes (objects and scenes touch disjoint rows)."""
    for m in numba.prange(source.shape[0]):
        if source[m] == m:
            voxels[m] = lay_out(m, objects, d)
    for m in numba.prange(source.shape[0]):
        if source[m] != m:
            _copy_layout(m, source[m], objects, voxels)
    for b in numba.prange(objects.object_of.shape[0]):
        _measure_scene(b, objects, d, normalized, hits, deepest)


class UprightMeasurement(NamedTuple):
    """The kernel's raw counts of one batch (a test hook), all (B, N) with 0 for padding.

    Attributes:
        inside: long, voxels of each object inside any other object.
        voxels: long, voxels of each object (``VoxelGrid.voxel_counts()``).
        max_depth: float64, deepest δ_p, metres.
    """

    inside: Tensor
    voxels: Tensor
    max_depth: Tensor


def measure_counts(
    scene: SceneBatch,
    voxel_size: float,
    distance: Distance = "normalized",
    snap: float = UPRIGHT_SNAP,
) -> UprightMeasurement | None:
    """The kernel's counts and depths of ``scene`` in float64 (see :func:`measure_upright`);
    None when an object is tilted by more than ``snap`` allows."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    shape = scene.mask.shape
    if not bool(scene.mask.any()):
        zeros = torch.zeros(shape, dtype=torch.long)
        return UprightMeasurement(zeros, zeros.clone(), torch.zeros(shape, dtype=torch.float64))
    packed = _pack(scene, float(voxel_size), snap)
    if packed is None:
        return None
    m = packed.scene.shape[0]
    hits = np.zeros(m, dtype=np.int64)
    voxels = np.zeros(m, dtype=np.int64)
    deepest = np.zeros(m)
    normalized = distance == "normalized"
    source = first_of_shape(packed.objects.sizes, packed.objects.exponents)
    compiled = (
        _measure_parallel
        if scene.num_scenes >= PARALLEL_MIN_SCENES and numba.get_num_threads() > 1
        else _measure_serial
    )
    compiled(packed.objects, float(voxel_size), normalized, hits, voxels, deepest, source)

    def spread(values: NDArray[Any]) -> Tensor:
        out = np.zeros(shape, dtype=values.dtype)
        out[packed.scene, packed.slot] = values
        return torch.from_numpy(out)

    return UprightMeasurement(spread(hits), spread(voxels), spread(deepest))


def measure_upright(
    scene: SceneBatch,
    voxel_size: float,
    distance: Distance = "normalized",
    snap: float = UPRIGHT_SNAP,
) -> PenetrationReport | None:
    """:func:`~sqpd.models.penetration.measure_penetration`, compiled, for upright scenes.

    Args:
        scene: B scenes of up to N objects, world frame (metres; quaternions x, y, z, w), of
            any float dtype: the measurement runs in float64.
        voxel_size: voxel edge ``d``, metres.
        distance: the depth measure of ``max_depth``.
        snap: metres: an object tilted by θ with θ ‖a‖ ≤ snap is measured upright (its surface
            moved by at most that; :data:`~sqpd.models.configs.UPRIGHT_SNAP`).

    Returns:
        The report of ``measure_penetration`` in the scene's dtype: ``ratio`` (B, N) the same
        counts over the same voxel counts, ``max_depth`` (B, N) the same depths up to float
        rounding (~1e-17 m in float64); or None when an object is tilted (its z-axis is not
        ±e_z) by more than ``snap`` allows: the caller then takes the torch path.
    """
    counts = measure_counts(scene, voxel_size, distance, snap)
    if counts is None:
        return None
    dtype = scene.dtype
    # hits / count in the scene's dtype, as measure_penetration divides them.
    ratio = counts.inside.to(dtype) / counts.voxels.clamp_min(1)
    return PenetrationReport(ratio=ratio, max_depth=counts.max_depth.to(dtype))
