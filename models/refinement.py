"""Separation on the surfaces: the repulsion's last steps, to a tolerance on the superquadrics.

The voxel potential of the thesis (Algorithm 1) sees a penetration only where a voxel centre
lies inside another object: at 5 mm voxels an overlap of a few millimetres, or a corner, has no
voxel in it, so the voxel rule "deepest voxel ≤ 5 mm" leaves real overlap (up to ~12 mm between
true boxes). This stage measures the overlap on the objects' surfaces instead and removes it:

1. Each object's surface is sampled about ``spacing`` apart, edges and corners included
   (:func:`surface_samples`): a grid on every face of its bounding box, border included,
   projected along the ray from the centre onto the superquadric (``x / F(x)``, with
   ``F = f^(e1/2)`` homogeneous of degree 1). For the box-like shapes of a tabletop the
   samples lie on the faces and edges themselves, so the deepest point of a convex object
   inside another (a corner, an edge or a face) is sampled.
2. For each ordered pair (i, j) of a scene with overlapping bounding spheres, the samples of i
   inside j give residuals ``r = δ + margin`` (δ: the depth measure of the repulsion, exact on
   flat faces; margin: :data:`MARGIN_SHARE` of the tolerance) and their Jacobians with respect
   to both objects' planar poses (x, y, yaw).
3. Every object takes a damped Gauss–Newton step on ``Σ r²`` over its own samples and the
   samples inside it (half the step: both objects of a contact move), capped per step as the
   voxel loop is. β scales the damping of translation (1 + β) against yaw (1 − β). (Holding
   still the objects whose contacts are all within the tolerance moved 1–2 % less but left a
   scene of 8 objects stuck at 1.03 mm: a held object does not yield to a squeezed neighbour.)
4. A scene is separated when no sample of any object lies deeper than ``tolerance`` inside
   another; it then stops moving.
5. Coarse to fine: a scene takes its first steps on the coarse samples (every
   ``coarse_stride``-th row and column of each face, its last ones and so its corners included:
   :func:`coarse_samples`). Once those are within the tolerance it is evaluated again, at the
   same poses, on every sample, and goes on with every sample: it stops on the full check
   only. The coarse steps cost ~1/stride² of a full one.

Shapes: M packed objects (:meth:`~sqpd.models.scene.SceneBatch.packed_index`), T samples,
P pairs, E sample-in-object entries. Metres, radians, world frame.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.columns import _expand, _shape_table, voxel_depth_gradient, voxel_depths
from sqpd.models.configs import COARSE_STRIDE, SURFACE_SPACING, Distance
from sqpd.models.geometry import log_implicit_function
from sqpd.models.poses import clip_norm, quaternion_to_matrix, yaw_matrix
from sqpd.models.scene import SceneBatch

#: Samples per side of a patch: samples are culled patch by patch before one by one.
PATCH = 8

#: The residual's margin as a share of the tolerance: a step aims this far past separation, so
#: that a scene ends within the tolerance in few steps; a larger margin moves objects farther
#: (0.5 → 0.25: Σ‖Δxy‖ / fcl bound −1 to −2 % on 3–8 objects, depth left still ≤ 1 mm,
#: bench/RESULTS.md).
MARGIN_SHARE = 0.25


@dataclass(frozen=True)
class SurfaceSamples:
    """Surface samples of M objects in patches (neighbouring samples of one face), grouped by
    object.

    Attributes:
        points: (T, 3) samples in their object's frame, metres, grouped by patch.
        patch_start: (Q,) long, index of each patch's first sample. patch_count: (Q,) long.
        centre: (Q, 3) each patch's centre (object frame, metres). radius: (Q,) the distance
            from it to its farthest sample, metres.
        start: (M,) long, index of each object's first patch. count: (M,) long, its patches.
        coarse: (T,) bool, the coarse samples (:func:`coarse_samples`).
    """

    points: Tensor
    patch_start: Tensor
    patch_count: Tensor
    centre: Tensor
    radius: Tensor
    start: Tensor
    count: Tensor
    coarse: Tensor


def coarse_samples(iu: Tensor, iv: Tensor, nu: int, nv: int, stride: int) -> Tensor:
    """Which samples of a face's nu × nv grid (rows iu, columns iv: long, same shape) are
    coarse (bool): those whose row and column are each every ``stride``-th or the last, so
    that the coarse samples hold every corner and every ``stride``-th sample of each edge.
    (Taking whole edges too cost 10–15 % more time per scene, for the same motion.)"""
    return ((iu % stride == 0) | (iu == nu - 1)) & ((iv % stride == 0) | (iv == nv - 1))


def _face_patches(size: Tensor, spacing: float, stride: int) -> tuple[Tensor, Tensor, Tensor]:
    """Points on the six faces of the box |x_k| ≤ a_k, about ``spacing`` apart, with the faces'
    borders (the box's edges and corners) and centre lines included (an odd count per axis),
    so that the faces' extremes are sampled too: (K, 3) points grouped by patch (PATCH ×
    PATCH neighbours of one face), (Q,) long, the points of each patch, and (K,) bool, the
    coarse points (:func:`coarse_samples` at ``stride``)."""
    axes = [
        torch.linspace(-float(a), float(a), 2 * math.ceil(float(a) / spacing) + 1,
                       dtype=size.dtype)
        for a in size
    ]  # fmt: skip
    points, patch_ids, coarse, offset = [], [], [], 0
    for k in range(3):
        others = [i for i in range(3) if i != k]
        nu, nv = len(axes[others[0]]), len(axes[others[1]])
        iu, iv = torch.meshgrid(torch.arange(nu), torch.arange(nv), indexing="ij")
        iu, iv = iu.reshape(-1), iv.reshape(-1)
        per_row = -(-nv // PATCH)
        patch = (iu // PATCH) * per_row + iv // PATCH
        on_grid = coarse_samples(iu, iv, nu, nv, stride)
        for side in (-1.0, 1.0):
            face = torch.empty(nu * nv, 3, dtype=size.dtype)
            face[:, k] = side * size[k]
            face[:, others[0]], face[:, others[1]] = axes[others[0]][iu], axes[others[1]][iv]
            points.append(face)
            coarse.append(on_grid)
            patch_ids.append(patch + offset)
            offset += per_row * -(-nu // PATCH)
    ids = torch.cat(patch_ids)
    order = torch.argsort(ids, stable=True)
    counts = torch.bincount(ids, minlength=offset)
    return torch.cat(points)[order], counts, torch.cat(coarse)[order]


@functools.lru_cache(maxsize=512)
def _object_samples(
    size: tuple[float, ...], exponents: tuple[float, ...], spacing: float, stride: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One object's samples (object frame, float64), its patch sizes, centres and radii, and
    which samples are coarse; cached by shape, since a service sees the same objects again and
    again."""
    a = torch.tensor(size, dtype=torch.float64)
    e = torch.tensor(exponents, dtype=torch.float64)
    grid, counts, coarse = _face_patches(a, spacing, stride)
    log_f = log_implicit_function(grid, a.expand_as(grid), e.expand(len(grid), 2))
    points = grid * torch.exp(-0.5 * e[0] * log_f)[:, None]
    owner = torch.repeat_interleave(torch.arange(len(counts)), counts)
    centre = torch.zeros(len(counts), 3, dtype=torch.float64).index_add_(0, owner, points)
    centre = centre / counts[:, None]
    reach = (points - centre[owner]).norm(dim=-1)
    radius = points.new_zeros(len(counts)).scatter_reduce(0, owner, reach, reduce="amax")
    return points, counts, centre, radius, coarse


def surface_samples(
    sizes: Tensor, exponents: Tensor, spacing: float, coarse_stride: int = COARSE_STRIDE
) -> SurfaceSamples:
    """Surface samples of M superquadrics (see the module docstring, step 1).

    Args:
        sizes: (M, 3) half-lengths, metres. exponents: (M, 2).
        spacing: distance between neighbouring samples on a face, metres.
        coarse_stride: the coarse samples' stride (:func:`coarse_samples`), ≥ 1.
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    if coarse_stride < 1:
        raise ValueError(f"coarse_stride must be >= 1, got {coarse_stride}")
    shapes = zip(sizes.detach().tolist(), exponents.detach().tolist(), strict=True)
    parts = [_object_samples(tuple(a), tuple(e), spacing, coarse_stride) for a, e in shapes]
    dtype = sizes.dtype
    if not parts:
        none = torch.zeros(0, dtype=torch.long)
        return SurfaceSamples(sizes.new_zeros(0, 3), none, none, sizes.new_zeros(0, 3),
                              sizes.new_zeros(0), none, none,
                              torch.zeros(0, dtype=torch.bool))  # fmt: skip
    points, counts, centres, radii, coarse = zip(*parts, strict=True)
    flat = torch.cat(points).to(dtype)
    patch_count = torch.cat(counts)
    patch_start = torch.cumsum(patch_count, 0) - patch_count
    centre = torch.cat(centres).to(dtype)
    radius = torch.cat(radii).to(dtype)
    count = torch.tensor([len(c) for c in counts], dtype=torch.long)
    start = torch.cumsum(count, 0) - count
    return SurfaceSamples(
        flat, patch_start, patch_count, centre, radius, start, count, torch.cat(coarse)
    )


def _in_frame(rotations: Tensor, positions: Tensor, i: Tensor, j: Tensor, local: Tensor) -> Tensor:
    """Points ``local`` (E, 3) of objects i (E,) seen in the frames of objects j (E,)."""
    world = (rotations[i] @ local[:, :, None])[:, :, 0] + positions[i]
    return (rotations[j].transpose(1, 2) @ (world - positions[j])[:, :, None])[:, :, 0]


@dataclass(frozen=True)
class SurfaceEntries:
    """Samples of i inside j, over all candidate pairs.

    Attributes:
        penetrator: (E,) packed index of i. penetrated: (E,) of j.
        depth: (E,) δ > 0, metres. world: (E, 3) the sample, world frame.
        gradient: (E, 3) ∂δ/∂w, world frame (δ grows along it).
    """

    penetrator: Tensor
    penetrated: Tensor
    depth: Tensor
    world: Tensor
    gradient: Tensor


def surface_entries(
    samples: SurfaceSamples,
    shape: Tensor,
    pairs: Tensor,
    rotations: Tensor,
    positions: Tensor,
    distance: Distance,
    coarse: Tensor | None = None,
) -> SurfaceEntries:
    """The samples of i inside j for candidate pairs (P, 2) of packed objects (i, j).

    Args:
        shape: (M, 10) shape constants of the objects (``columns._shape_table``).
        rotations: (M, 3, 3) and positions (M, 3): the objects' poses, world frame.
        coarse: (M,) bool, the objects i whose coarse samples alone are taken; None: none.
    """
    # Patches of i whose bounding sphere reaches j's bounding box, then their samples in it.
    owner, rank = _expand(samples.count[pairs[:, 0]])
    i, j = pairs[owner, 0], pairs[owner, 1]
    patch = samples.start[i] + rank
    centre = _in_frame(rotations, positions, i, j, samples.centre[patch])
    near = (centre.abs() <= shape[j, :3] + samples.radius[patch, None]).all(-1)
    patch, i, j = patch[near], i[near], j[near]
    owner, rank = _expand(samples.patch_count[patch])
    i, j = i[owner], j[owner]
    index = samples.patch_start[patch][owner] + rank
    if coarse is not None:
        taken = ~coarse[i] | samples.coarse[index]
        i, j, index = i[taken], j[taken], index[taken]
    local = samples.points[index]
    in_j = _in_frame(rotations, positions, i, j, local)
    near = (in_j.abs() <= shape[j, :3]).all(-1)
    i, j, in_j = i[near], j[near], in_j[near]
    world = (rotations[j] @ in_j[:, :, None])[:, :, 0] + positions[j]
    terms = voxel_depths(in_j, shape[j], distance)
    inside = terms.active
    gradient = voxel_depth_gradient(terms)[inside]
    world_gradient = (rotations[j][inside] @ gradient[:, :, None])[:, :, 0]
    return SurfaceEntries(i[inside], j[inside], terms.depth[inside], world[inside],
                          world_gradient)  # fmt: skip


def scene_pairs(scene_of: Tensor, positions: Tensor, radius: Tensor, active: Tensor) -> Tensor:
    """(P, 2) ordered pairs (i, j), i ≠ j, of packed objects of one active scene whose bounding
    spheres (radius (M,), metres) overlap."""
    same = scene_of[:, None] == scene_of[None, :]
    close = (positions[:, None] - positions[None, :]).norm(dim=-1) < radius[:, None] + radius
    ok = same & close & active[scene_of][:, None]
    ok.fill_diagonal_(False)
    pairs: Tensor = ok.nonzero()
    return pairs


@dataclass(frozen=True)
class Separation:
    """What :func:`separate` did, per packed object and per scene.

    Attributes:
        xy: (M, 2) translation of each object, metres. yaw: (M,) its turn about world z through
            its centre, radians.
        iterations: (B,) Gauss–Newton steps taken. separated: (B,) bool, the deepest sample is
            within the tolerance. depth: (B,) the deepest sample penetration at the end, metres.
        initial_depth: (B,) the deepest sample penetration before, metres: of the coarse
            samples alone when those were not within the tolerance (step 5 of the module
            docstring), a lower bound then.
    """

    xy: Tensor
    yaw: Tensor
    iterations: Tensor
    separated: Tensor
    depth: Tensor
    initial_depth: Tensor


def _planar_jacobians(entries: SurfaceEntries, positions: Tensor) -> tuple[Tensor, Tensor]:
    """(E, 3) ∂δ/∂(x, y, yaw) of the penetrating object i and of the penetrated one j."""
    g = entries.gradient
    arm_i = entries.world - positions[entries.penetrator]
    arm_j = entries.world - positions[entries.penetrated]
    turn_i = g[:, 1] * arm_i[:, 0] - g[:, 0] * arm_i[:, 1]
    turn_j = g[:, 1] * arm_j[:, 0] - g[:, 0] * arm_j[:, 1]
    return (torch.stack((g[:, 0], g[:, 1], turn_i), -1),
            -torch.stack((g[:, 0], g[:, 1], turn_j), -1))  # fmt: skip


def _deepest(entries: SurfaceEntries, scene_of: Tensor, b: int) -> Tensor:
    """(B,) the deepest entry of each scene (0 without any), metres."""
    return entries.depth.new_zeros(b).scatter_reduce(
        0, scene_of[entries.penetrator], entries.depth, reduce="amax"
    )


def separate(
    scene: SceneBatch,
    tolerance: Tensor,
    *,
    distance: Distance = "normalized",
    spacing: float = SURFACE_SPACING,
    iterations: int = 30,
    balance: float = 0.0,
    max_translation_step: float | None = 0.005,
    max_rotation_step: float | None = 0.2,
    coarse_stride: int = COARSE_STRIDE,
) -> Separation:
    """Move the objects of every scene apart until no surface sample lies deeper than the
    scene's ``tolerance`` inside another object (see the module docstring).

    Args:
        scene: B scenes of up to N objects, world frame.
        tolerance: (B,) deepest penetration accepted per scene, metres.
        distance: the depth measure.
        spacing: distance between surface samples, metres.
        iterations: cap on Gauss–Newton steps.
        balance: β in (−1, 1): the damping of translation scales with 1/(1 + β), of yaw with
            1/(1 − β).
        max_translation_step, max_rotation_step: caps per step (metres, radians) or None.
        coarse_stride: the first steps' samples (module docstring, step 5); 1: every sample.
    """
    scene_of, slot_of, _ = scene.packed_index()
    b, m = scene.num_scenes, scene_of.shape[0]
    sizes, exponents = scene.sizes[scene_of, slot_of], scene.exponents[scene_of, slot_of]
    samples = surface_samples(sizes, exponents, spacing, coarse_stride)
    shape = _shape_table(sizes, exponents)
    radius = sizes.norm(dim=-1)
    base_rotation = quaternion_to_matrix(scene.quaternions[scene_of, slot_of])
    base_position = scene.positions[scene_of, slot_of]
    dtype = base_position.dtype
    xy, yaw = base_position.new_zeros(m, 2), base_position.new_zeros(m)
    active = torch.ones(b, dtype=torch.bool)
    coarse = torch.full((b,), coarse_stride > 1)
    steps = torch.zeros(b, dtype=torch.long)
    depth = base_position.new_zeros(b)
    initial = depth
    margin = MARGIN_SHARE * tolerance[scene_of]
    weights = base_position.new_tensor([1 / (1 + balance), 1 / (1 + balance), 1 / (1 - balance)])
    for step in range(iterations + 1):
        rotations = yaw_matrix(yaw) @ base_rotation
        positions = base_position + torch.nn.functional.pad(xy, (0, 1))
        pairs = scene_pairs(scene_of, positions, radius, active)
        entries = surface_entries(samples, shape, pairs, rotations, positions, distance,
                                  coarse[scene_of])  # fmt: skip
        deepest = _deepest(entries, scene_of, b)
        finer = coarse & (deepest <= tolerance)
        if bool(finer.any()):  # coarse samples within the tolerance: every sample, same poses
            coarse &= ~finer
            entries = surface_entries(samples, shape, pairs, rotations, positions, distance,
                                      coarse[scene_of])  # fmt: skip
            deepest = _deepest(entries, scene_of, b)
        depth = torch.where(active, deepest, depth)
        if step == 0:
            initial = depth.clone()
        active &= depth > tolerance
        if step == iterations or not bool(active.any()):
            break
        steps += active.long()
        jac_i, jac_j = _planar_jacobians(entries, positions)
        residual = entries.depth + margin[entries.penetrator]
        gradient = base_position.new_zeros(m, 3)
        hessian = base_position.new_zeros(m, 3, 3)
        for index, jac in ((entries.penetrator, jac_i), (entries.penetrated, jac_j)):
            gradient.index_add_(0, index, residual[:, None] * jac)
            hessian.index_add_(0, index, jac[:, :, None] * jac[:, None, :])
        # Arms of the yaw column are metres: scale it by each object's radius so that the
        # damping is the same fraction of both kinds of curvature.
        scale = torch.stack((torch.ones_like(radius), torch.ones_like(radius), 1 / radius), -1)
        h = hessian * scale[:, :, None] * scale[:, None, :]
        damping = 1e-3 * h.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-12)
        h = h + torch.diag_embed(damping[:, None] * weights)
        delta = -0.5 * torch.linalg.solve(h, (gradient * scale)[:, :, None])[:, :, 0] * scale
        moving = active[scene_of] & (hessian.diagonal(dim1=1, dim2=2).sum(-1) > 0)
        delta = torch.where(moving[:, None], delta, torch.zeros((), dtype=dtype))
        xy = xy + clip_norm(delta[:, :2], max_translation_step)
        yaw = yaw + clip_norm(delta[:, 2:], max_rotation_step)[:, 0]
    return Separation(xy, yaw, steps, depth <= tolerance, depth, initial)


def surface_depth(
    scene: SceneBatch, distance: Distance = "normalized", spacing: float = SURFACE_SPACING
) -> Tensor:
    """(B,) the deepest surface sample of any object inside another, per scene, metres: the
    check :func:`separate` stops on, without moving anything."""
    b = scene.num_scenes
    none = separate(scene, scene.sizes.new_zeros(b), distance=distance, spacing=spacing,
                    iterations=0, coarse_stride=1)  # fmt: skip
    depth: Tensor = none.depth
    return depth
