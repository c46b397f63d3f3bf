"""Evaluation metrics of the thesis (§4.2, §4.3).

Per-object and per-scene metrics, batched over scenes with the (B, N) object mask of
:class:`~sqpd.models.scene.SceneBatch`:

* :func:`position_error`: xy Euclidean distance between predicted and true positions, cm (§4.2.1).
* :func:`orientation_error`: yaw difference, degrees, modulo the yaw symmetry of the true shape
  (:func:`yaw_symmetry`), so reported over boxes: cylinders have no defined yaw error (§4.2.1).
* :func:`flow_error`: mean Euclidean error of the flows of workspace voxels that lie inside the
  true objects before the push, cm (§4.2.2). Works when the predicted objects are the true ones
  (GT-SQPD-Net) and when they are recognised objects that differ from them (R-SQPD-Net).
* :func:`penetration_ratio`: mean over objects of the share of an object's voxels inside any
  other object, percent (§4.3).

Per-object metrics are (B, N) with NaN where the metric is undefined (padding, and cylinders for
the orientation error); :func:`scene_mean` averages the defined entries of each scene.
:mod:`sqpd.models.evaluation.tables` lays per-scene values out as the thesis's tables.

Frames and units: world frame, positions metres, quaternions (x, y, z, w); metrics are reported
in centimetres, degrees and percent as in the thesis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.geometry import log_implicit_function, normalized_distance
from sqpd.models.measurement import MEASUREMENT, PenetrationMeasure
from sqpd.models.poses import planar_split, quaternion_to_matrix
from sqpd.models.scene import SceneBatch

#: Centimetres per metre.
CM = 100.0

#: |e2 − 1| at or below which a shape's horizontal section counts as round (a circle when
#: a1 ≈ a2, an ellipse otherwise). The official encoding gives cylinders e2 = 1 and boxes e2 = 0.2.
#: At e2 = 0.9 a square-section superquadric's radius at 45° is 2^((1 − e2)/2) ≈ 1.035 times its
#: radius at 0°: within 3.5 % of a circle, below what the yaw of a point-cloud fit resolves.
ROUND_EXPONENT_TOL = 0.1

#: |a1 − a2| (metres) at or below which a section counts as square (or circular). 1 mm of
#: half-length is 2 mm of full extent, half the 4 mm voxel of the evaluation workspace; the
#: official simulated square boxes have exactly equal sides.
SQUARE_SIZE_TOL = 1e-3


# ---------------------------------------------------------------------------------------------
# Validation helpers


def _check_shape(name: str, value: Tensor, shape: tuple[int, ...]) -> None:
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")


def _check_mask(name: str, mask: Tensor, shape: tuple[int, ...]) -> None:
    _check_shape(name, mask, shape)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor, got {mask.dtype}")


def _check_bn(name: str, value: Tensor, last: int) -> tuple[int, int]:
    if value.ndim != 3 or value.shape[-1] != last:
        raise ValueError(f"{name} must have shape (B, N, {last}), got {tuple(value.shape)}")
    return int(value.shape[0]), int(value.shape[1])


# ---------------------------------------------------------------------------------------------
# Per-object and per-scene metrics


def scene_mean(per_object: Tensor) -> Tensor:
    """(B,) mean over each scene's defined (non-NaN) entries of a (B, N) per-object metric.

    A scene without any defined entry (for example, the orientation error of a scene of
    cylinders only) gets NaN, so that aggregation can leave it out.
    """
    if per_object.ndim != 2:
        raise ValueError(f"per_object must have shape (B, N), got {tuple(per_object.shape)}")
    defined = ~torch.isnan(per_object)
    total = torch.where(defined, per_object, torch.zeros_like(per_object)).sum(-1)
    count = defined.sum(-1)
    mean = total / count.clamp_min(1).to(per_object.dtype)
    return torch.where(count > 0, mean, torch.full_like(mean, math.nan))


def position_error(pred_positions: Tensor, true_positions: Tensor, mask: Tensor) -> Tensor:
    """xy Euclidean position error of every object (§4.2.1), centimetres.

    Args:
        pred_positions: (B, N, 3) (or (B, N, 2)) predicted object centres, metres, world frame.
        true_positions: (B, N, 3) (or (B, N, 2)) ground-truth centres, same frame and shape.
        mask: (B, N) bool, True for real objects.

    Returns:
        (B, N) ‖(p̂ − p)_xy‖ in cm; NaN for padding. Height is ignored, as in the thesis.
    """
    if pred_positions.ndim != 3 or pred_positions.shape[-1] not in (2, 3):
        raise ValueError(
            f"pred_positions must have shape (B, N, 3) or (B, N, 2), "
            f"got {tuple(pred_positions.shape)}"
        )
    _check_shape("true_positions", true_positions, tuple(pred_positions.shape))
    _check_mask("mask", mask, tuple(pred_positions.shape[:2]))
    error = (pred_positions[..., :2] - true_positions[..., :2]).norm(dim=-1) * CM
    return torch.where(mask, error, torch.full_like(error, math.nan))


def scene_position_error(pred_positions: Tensor, true_positions: Tensor, mask: Tensor) -> Tensor:
    """(B,) mean over each scene's objects of :func:`position_error`, cm."""
    return scene_mean(position_error(pred_positions, true_positions, mask))


def yaw_symmetry(
    sizes: Tensor,
    exponents: Tensor,
    exponent_tol: float = ROUND_EXPONENT_TOL,
    size_tol: float = SQUARE_SIZE_TOL,
) -> Tensor:
    """Yaw symmetry period of upright superquadrics, radians: 0, π/2 or π.

    The yaw of an upright superquadric only shows in its horizontal section
    ``|x/a1|^(2/e2) + |y/a2|^(2/e2) ≤ 1``, which depends on a1, a2 and e2 alone:

    * round (``|e2 − 1| ≤ exponent_tol``) and square (``|a1 − a2| ≤ size_tol``): a circle, e.g.
      a cylinder. Every yaw looks the same: period 0, meaning the yaw error is undefined.
    * square but not round: a square box (or a square-section rounded or diamond shape):
      period π/2.
    * otherwise (``|a1 − a2| > size_tol``): a rectangle-like box or an ellipse-section
      shape: period π.

    See :data:`ROUND_EXPONENT_TOL` and :data:`SQUARE_SIZE_TOL` for the default tolerances.

    Args:
        sizes: (..., 3) half-lengths a1, a2, a3, metres.
        exponents: (..., 2) exponents e1, e2, leading shape as ``sizes``.
        exponent_tol: tolerance on |e2 − 1| for a round section.
        size_tol: tolerance on |a1 − a2| for a square section, metres.

    Returns:
        (...) period in radians, dtype of ``sizes``.
    """
    if sizes.shape[-1:] != (3,):
        raise ValueError(f"sizes must have shape (..., 3), got {tuple(sizes.shape)}")
    _check_shape("exponents", exponents, (*sizes.shape[:-1], 2))
    if not exponent_tol >= 0 or not size_tol >= 0:
        raise ValueError(f"exponent_tol and size_tol must be >= 0, got {exponent_tol}, {size_tol}")
    square = (sizes[..., 0] - sizes[..., 1]).abs() <= size_tol
    round_ = (exponents[..., 1] - 1.0).abs() <= exponent_tol
    period = torch.full_like(sizes[..., 0], math.pi)
    period = torch.where(square, torch.full_like(period, math.pi / 2), period)
    return torch.where(square & round_, torch.zeros_like(period), period)


def _planar_yaw(quaternions: Tensor) -> Tensor:
    rotation = quaternion_to_matrix(quaternions)
    yaw, _, _, _ = planar_split(rotation, torch.zeros_like(quaternions[..., :3]))
    return yaw


def orientation_error(
    pred_quaternions: Tensor,
    true_quaternions: Tensor,
    sizes: Tensor,
    exponents: Tensor,
    mask: Tensor,
    exponent_tol: float = ROUND_EXPONENT_TOL,
    size_tol: float = SQUARE_SIZE_TOL,
) -> Tensor:
    """Yaw error of every object modulo its shape's yaw symmetry (§4.2.1), degrees.

    The yaw of each orientation is that of its planar part C of T = C·U
    (:func:`~sqpd.models.poses.planar_split`): the rotation about world z, exact for tilted
    objects too. The difference Δ is reduced modulo the period P of the *true* shape
    (:func:`yaw_symmetry`) to ``min(Δ mod P, P − Δ mod P)`` ∈ [0, P/2]: at most 90° for boxes,
    45° for square boxes. Shapes with P = 0 (cylinders) have no yaw error: NaN, so the error
    is reported over boxes.

    Args:
        pred_quaternions: (B, N, 4) predicted orientations (x, y, z, w), world frame.
        true_quaternions: (B, N, 4) ground-truth orientations, world frame.
        sizes: (B, N, 3) true half-lengths, metres. exponents: (B, N, 2) true exponents.
        mask: (B, N) bool, True for real objects.
        exponent_tol, size_tol: symmetry tolerances, see :func:`yaw_symmetry`.

    Returns:
        (B, N) errors in degrees; NaN for padding and for shapes without a defined yaw.
    """
    b, n = _check_bn("pred_quaternions", pred_quaternions, 4)
    _check_shape("true_quaternions", true_quaternions, (b, n, 4))
    _check_shape("sizes", sizes, (b, n, 3))
    _check_shape("exponents", exponents, (b, n, 2))
    _check_mask("mask", mask, (b, n))
    period = yaw_symmetry(sizes, exponents, exponent_tol, size_tol).to(pred_quaternions.dtype)
    # Padding may hold zero quaternions; give them the identity so nothing turns NaN early.
    identity = torch.zeros_like(pred_quaternions)
    identity[..., 3] = 1.0
    pred = torch.where(mask[..., None], pred_quaternions, identity)
    true = torch.where(mask[..., None], true_quaternions, identity)
    delta = _planar_yaw(pred) - _planar_yaw(true)
    defined = mask & (period > 0)
    safe_period = torch.where(defined, period, torch.full_like(period, 2 * math.pi))
    residue = torch.remainder(delta, safe_period)
    error = torch.minimum(residue, safe_period - residue).clamp_min(0.0)
    return torch.where(defined, torch.rad2deg(error), torch.full_like(error, math.nan))


def scene_orientation_error(
    pred_quaternions: Tensor,
    true_quaternions: Tensor,
    sizes: Tensor,
    exponents: Tensor,
    mask: Tensor,
) -> Tensor:
    """(B,) mean over each scene's boxes of :func:`orientation_error`, degrees (NaN: no box)."""
    return scene_mean(orientation_error(pred_quaternions, true_quaternions, sizes, exponents, mask))


def penetration_ratio(scene: SceneBatch, measure: PenetrationMeasure = MEASUREMENT) -> Tensor:
    """Penetration ratio of every scene (§4.3), percent.

    For each object, the share of its object-centric voxels whose centre lies inside any other
    object of the scene; averaged over the scene's objects. The voxel-count error of the ratio
    scales with the voxel size (see :class:`~sqpd.models.measurement.PenetrationMeasure`).

    Args:
        scene: the scenes (world frame, metres).
        measure: the measurement (default: the project's one, :data:`MEASUREMENT`).

    Returns:
        (B,) percent in [0, 100]; 0 for a scene without objects.
    """
    return measure(scene).scene_ratio(scene.mask) * 100.0


# ---------------------------------------------------------------------------------------------
# Flow error (§4.2.2)


@dataclass(frozen=True)
class WorkspaceGrid:
    """A regular voxel grid over an axis-aligned workspace box (§4.2.2).

    Voxel centres are ``lower + (i + 1/2) · voxel_size`` for ``0 ≤ i < shape`` along each
    axis, with ``shape = ceil((upper − lower) / voxel_size)`` (a float tolerance of 1e-6 voxel
    keeps an exact multiple from gaining a voxel), so the grid covers ``[lower, lower + shape ·
    voxel_size]``. The default is the official SQPD-Net workspace (robot base frame) with 4 mm
    voxels. For scenes in another frame (e.g. :func:`~sqpd.models.scene_builder.random_scenes`,
    centred on the origin on a table at z = 0), use :meth:`shifted` or :meth:`enclosing`.

    Attributes:
        lower: (x, y, z) lower corner, metres.
        upper: (x, y, z) upper corner, metres.
        voxel_size: voxel edge, metres.
    """

    lower: tuple[float, float, float] = (0.149, -0.256, 0.243)
    upper: tuple[float, float, float] = (0.661, 0.256, 0.435)
    voxel_size: float = 0.004

    def __post_init__(self) -> None:
        if len(self.lower) != 3 or len(self.upper) != 3:
            raise ValueError(f"lower and upper must have 3 entries, got {self.lower}, {self.upper}")
        if not all(math.isfinite(v) for v in (*self.lower, *self.upper)):
            raise ValueError("lower and upper must be finite")
        if not all(u > lo for lo, u in zip(self.lower, self.upper, strict=True)):
            raise ValueError(
                f"upper must exceed lower on every axis, got {self.lower}, {self.upper}"
            )
        if not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxels along x, y, z."""
        nx, ny, nz = (
            max(1, math.ceil((u - lo) / self.voxel_size - 1e-6))
            for lo, u in zip(self.lower, self.upper, strict=True)
        )
        return nx, ny, nz

    @property
    def num_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    def centres(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """(V, 3) all voxel centres, metres, x slowest and z fastest (the linear index order)."""
        axes = [
            lo + (torch.arange(n, dtype=dtype) + 0.5) * self.voxel_size
            for lo, n in zip(self.lower, self.shape, strict=True)
        ]
        grid = torch.meshgrid(*axes, indexing="ij")
        return torch.stack(grid, dim=-1).reshape(-1, 3)

    def shifted(self, offset: Sequence[float]) -> WorkspaceGrid:
        """The same grid translated by ``offset`` (x, y, z), metres: e.g. into a scene frame."""
        if len(offset) != 3:
            raise ValueError(f"offset must have 3 entries, got {len(offset)}")
        lo = tuple(v + float(o) for v, o in zip(self.lower, offset, strict=True))
        up = tuple(v + float(o) for v, o in zip(self.upper, offset, strict=True))
        return WorkspaceGrid((lo[0], lo[1], lo[2]), (up[0], up[1], up[2]), self.voxel_size)

    @staticmethod
    def enclosing(scene: SceneBatch, voxel_size: float, margin: float = 0.0) -> WorkspaceGrid:
        """The smallest grid with corner ``min − margin`` that holds every real object's box.

        Each object's world axis-aligned box is ``p ± |R| a`` (a superquadric lies inside its
        box ``|x| ≤ a``).
        """
        if not bool(scene.mask.any()):
            raise ValueError("scene must hold at least one real object")
        m = scene.mask
        rotation = quaternion_to_matrix(scene.quaternions[m]).detach()
        half = (rotation.abs() @ scene.sizes[m].detach().unsqueeze(-1)).squeeze(-1)
        p = scene.positions[m].detach()
        lo = ((p - half).amin(0) - margin).tolist()
        up = ((p + half).amax(0) + margin).tolist()
        return WorkspaceGrid((lo[0], lo[1], lo[2]), (up[0], up[1], up[2]), voxel_size)


@dataclass(frozen=True)
class _Flat:
    """Real objects of a scene batch, flattened: scene index, slot, pose, shape."""

    scene: Tensor
    slot: Tensor
    rotation: Tensor
    position: Tensor
    sizes: Tensor
    exponents: Tensor


def _flatten(scene: SceneBatch) -> _Flat:
    scene_of, slot_of = scene.mask.nonzero(as_tuple=True)
    return _Flat(
        scene_of,
        slot_of,
        quaternion_to_matrix(scene.quaternions[scene_of, slot_of]),
        scene.positions[scene_of, slot_of],
        scene.sizes[scene_of, slot_of],
        scene.exponents[scene_of, slot_of],
    )


@dataclass(frozen=True)
class GridVoxels:
    """Workspace voxels inside the objects of a scene batch, each assigned to one object.

    Attributes:
        scene: (U,) scene index of each voxel.
        slot: (U,) object slot (in the scene's N) the voxel is assigned to.
        index: (U,) linear voxel index in the grid (x slowest, z fastest).
        centres: (U, 3) voxel centres, world frame, metres.
    """

    scene: Tensor
    slot: Tensor
    index: Tensor
    centres: Tensor


def voxels_inside(scene: SceneBatch, grid: WorkspaceGrid, budget: int = 2_000_000) -> GridVoxels:
    """The grid voxels whose centre lies strictly inside any real object (``log f < 0``).

    Candidates are the voxels of each object's world axis-aligned box, enumerated as one ragged
    list (in chunks of about ``budget`` candidates, to bound memory; an object is never split).
    A voxel inside several objects (penetrating ground truth) is assigned to the one it is
    deepest in: the most negative :func:`~sqpd.models.geometry.normalized_distance`, i.e. the
    object whose surface is farthest from the voxel (metric depth, not slot order, so the
    result does not depend on how objects are ordered). Voxels outside the grid
    are not counted: an object partly outside the workspace is clipped to it.

    Returns:
        The voxels, sorted by (scene, linear index).
    """
    flat = _flatten(scene)
    dtype = scene.dtype
    d = grid.voxel_size
    shape = torch.tensor(grid.shape)
    lower = torch.tensor(grid.lower, dtype=dtype)
    with torch.no_grad():
        half = (flat.rotation.abs() @ flat.sizes.unsqueeze(-1)).squeeze(-1)
        lo = torch.ceil((flat.position - half - lower) / d - 0.5).long()
        hi = torch.floor((flat.position + half - lower) / d - 0.5).long() + 1
        lo = torch.minimum(lo.clamp_min(0), shape)
        hi = torch.minimum(hi.clamp_min(0), shape)
        extent = (hi - lo).clamp_min(0)
        count = extent.prod(-1)
        first = torch.cumsum(count, 0) - count
        chunk_of = first // max(1, budget)
        nyz = int(shape[1] * shape[2])
        nz = int(shape[2])
        num_voxels = grid.num_voxels
        keys: list[Tensor] = []
        owners: list[Tensor] = []
        frames: list[Tensor] = []
        points: list[Tensor] = []
        for chunk in torch.unique(chunk_of).tolist():
            objects = (chunk_of == chunk).nonzero(as_tuple=True)[0]
            owner = torch.repeat_interleave(objects, count[objects])
            if owner.numel() == 0:
                continue
            local = torch.arange(owner.shape[0]) - torch.repeat_interleave(
                first[objects] - first[objects[0]], count[objects]
            )
            ext = extent[owner]
            ijk = (
                torch.stack(
                    (
                        local // (ext[:, 1] * ext[:, 2]),
                        (local // ext[:, 2]) % ext[:, 1],
                        local % ext[:, 2],
                    ),
                    dim=-1,
                )
                + lo[owner]
            )
            centre = lower + (ijk.to(dtype) + 0.5) * d
            in_frame = torch.einsum(
                "eba,eb->ea", flat.rotation[owner], centre - flat.position[owner]
            )
            log_f = log_implicit_function(in_frame, flat.sizes[owner], flat.exponents[owner])
            inside = log_f < 0
            owner, ijk, centre, in_frame = (
                owner[inside],
                ijk[inside],
                centre[inside],
                in_frame[inside],
            )
            keys.append(
                flat.scene[owner] * num_voxels + ijk[:, 0] * nyz + ijk[:, 1] * nz + ijk[:, 2]
            )
            owners.append(owner)
            frames.append(in_frame)
            points.append(centre)
        if not keys:
            empty = torch.zeros(0, dtype=torch.long)
            return GridVoxels(empty, empty, empty, scene.positions.new_zeros((0, 3)))
        key, owner_all = torch.cat(keys), torch.cat(owners)
        frame_all, centre_all = torch.cat(frames), torch.cat(points)
        order = torch.argsort(key, stable=True)
        key, owner_all, centre_all = key[order], owner_all[order], centre_all[order]
        starts = torch.ones_like(key, dtype=torch.bool)
        starts[1:] = key[1:] != key[:-1]
        group = torch.cumsum(starts, 0) - 1
        shared = (torch.bincount(group) > 1)[group]
        keep = starts & ~shared
        # A voxel inside several objects goes with the one it is deepest in: sort the (few)
        # shared entries by (key, depth) and keep the first of each key.
        idx = shared.nonzero(as_tuple=True)[0]
        if idx.numel():
            o = owner_all[idx]
            depth = normalized_distance(frame_all[order[idx]], flat.sizes[o], flat.exponents[o])
            by_depth = torch.argsort(torch.nan_to_num(depth, nan=0.0), stable=True)
            by_key = by_depth[torch.argsort(key[idx][by_depth], stable=True)]
            ranked = idx[by_key]
            winner = torch.ones_like(ranked, dtype=torch.bool)
            winner[1:] = key[ranked[1:]] != key[ranked[:-1]]
            keep[ranked[winner]] = True
        key, owner_all, centre_all = key[keep], owner_all[keep], centre_all[keep]
        return GridVoxels(
            scene=key // num_voxels,
            slot=flat.slot[owner_all],
            index=key % num_voxels,
            centres=centre_all,
        )


def _rigid_flow(
    points: Tensor,
    before_rotation: Tensor,
    before_position: Tensor,
    after_rotation: Tensor,
    after_position: Tensor,
) -> Tensor:
    """(U, 3) ``T_after T_before⁻¹ x − x`` for world points x (U, 3) and per-point poses."""
    in_frame = torch.einsum("uba,ub->ua", before_rotation, points - before_position)
    moved = torch.einsum("uab,ub->ua", after_rotation, in_frame) + after_position
    return moved - points


def _check_after(name_p: str, positions: Tensor, name_q: str, quats: Tensor, mask: Tensor) -> None:
    b, n = mask.shape
    _check_shape(name_p, positions, (b, n, 3))
    _check_shape(name_q, quats, (b, n, 4))
    if not bool(torch.isfinite(positions[mask]).all()):
        raise ValueError(f"{name_p} must be finite for real objects")
    if not bool(torch.isfinite(quats[mask]).all()) or bool((quats[mask].norm(dim=-1) < 1e-6).any()):
        raise ValueError(f"{name_q} must be finite and non-zero for real objects")


def flow_error(
    true_before: SceneBatch,
    true_after_positions: Tensor,
    true_after_quaternions: Tensor,
    pred_before: SceneBatch,
    pred_after_positions: Tensor,
    pred_after_quaternions: Tensor,
    grid: WorkspaceGrid | None = None,
    budget: int = 2_000_000,
) -> Tensor:
    """Flow error of every scene (§4.2.2), centimetres.

    1. The voxels of ``grid`` whose centre lies inside a true object before the push
       (:func:`voxels_inside`; a voxel inside two penetrating true objects goes with the deeper).
    2. True flow: the voxel moved rigidly with its true object, ``T_after T_before⁻¹ x − x``.
    3. Predicted flow: the voxel moved rigidly with the *predicted* object that contains it
       before the push, by that object's own before and after poses. Inside several predicted
       objects, the one it is deepest in (most negative
       :func:`~sqpd.models.geometry.normalized_distance`: farthest from that object's surface,
       independent of slot order) moves it. Inside none (a recognition that missed part of an
       object), its predicted flow is 0: the prediction says nothing moves there, so the error
       is the true displacement.
       Voxels inside predicted objects but in no true object are not counted (step 1).
    4. The mean over the scene's voxels of ‖true flow − predicted flow‖.

    GT-SQPD-Net: ``pred_before = true_before`` with predicted after-poses (see
    :func:`flow_error_gt`). R-SQPD-Net: ``pred_before`` holds the recognised objects (any
    number N' of slots) and their poses before the push, ``pred_after_*`` their predicted poses.
    When ``pred_before is true_before`` each voxel moves with its own true object directly (the
    same result as the general rule, without the containment tests).

    Args:
        true_before: (B scenes, N slots) true objects and poses before the push, world frame.
        true_after_positions: (B, N, 3) true positions after the push, metres.
        true_after_quaternions: (B, N, 4) true orientations after the push (x, y, z, w).
        pred_before: (B, N') predicted (recognised) objects and poses before the push.
        pred_after_positions: (B, N', 3) their predicted positions after the push, metres.
        pred_after_quaternions: (B, N', 4) their predicted orientations after the push.
        grid: the workspace grid (default: the official workspace, 4 mm voxels).
        budget: candidate voxels per vectorised chunk (bounds memory).

    Returns:
        (B,) mean flow error in cm; NaN for a scene with no voxel inside a true object.
    """
    grid = WorkspaceGrid() if grid is None else grid
    b = true_before.num_scenes
    if pred_before.num_scenes != b:
        raise ValueError(
            f"pred_before must have {b} scenes like true_before, got {pred_before.num_scenes}"
        )
    if pred_before.dtype != true_before.dtype:
        raise ValueError(
            f"pred_before must have dtype {true_before.dtype}, got {pred_before.dtype}"
        )
    _check_after(
        "true_after_positions",
        true_after_positions,
        "true_after_quaternions",
        true_after_quaternions,
        true_before.mask,
    )
    _check_after(
        "pred_after_positions",
        pred_after_positions,
        "pred_after_quaternions",
        pred_after_quaternions,
        pred_before.mask,
    )
    dtype = true_before.dtype
    with torch.no_grad():
        voxels = voxels_inside(true_before, grid, budget)
        s, k, x = voxels.scene, voxels.slot, voxels.centres
        true_flow = _rigid_flow(
            x,
            _safe_rotations(true_before.quaternions, true_before.mask)[s, k],
            true_before.positions[s, k],
            _safe_rotations(true_after_quaternions.to(dtype), true_before.mask)[s, k],
            true_after_positions[s, k].to(dtype),
        )
        pos_after = pred_after_positions.to(dtype)
        rot_after = _safe_rotations(pred_after_quaternions.to(dtype), pred_before.mask)
        if pred_before is true_before:
            # The predicted objects are the true ones: each voxel moves with its own object.
            pred_flow = _rigid_flow(
                x,
                _safe_rotations(true_before.quaternions, true_before.mask)[s, k],
                true_before.positions[s, k],
                rot_after[s, k],
                pos_after[s, k],
            )
            return _scene_flow_mean((true_flow - pred_flow).norm(dim=-1), s, b)
        # Predicted objects of every scene, with padding given a harmless identity pose.
        n_pred = pred_before.max_objects
        pmask = pred_before.mask
        rot_before = _safe_rotations(pred_before.quaternions, pmask)
        sizes = torch.where(pmask[..., None], pred_before.sizes, torch.ones_like(pred_before.sizes))
        exps = torch.where(
            pmask[..., None], pred_before.exponents, torch.ones_like(pred_before.exponents)
        )
        errors: list[Tensor] = []
        step = max(1, budget // max(1, n_pred))
        for start in range(0, x.shape[0], step):
            xs, ss = x[start : start + step], s[start : start + step]
            # (U, N', 3) each voxel in each predicted object's frame of its scene.
            in_frame = torch.einsum(
                "unba,unb->una", rot_before[ss], xs[:, None, :] - pred_before.positions[ss]
            )
            log_f = log_implicit_function(in_frame, sizes[ss], exps[ss])
            inside = (log_f < 0) & pmask[ss]
            hits = inside.sum(-1)
            j = inside.to(torch.uint8).argmax(-1)  # the only object holding it, if one
            several = (hits > 1).nonzero(as_tuple=True)[0]
            if several.numel():
                sv = ss[several]
                depth = normalized_distance(in_frame[several], sizes[sv], exps[sv])
                depth = torch.nan_to_num(depth, nan=0.0)
                j[several] = torch.where(inside[several], depth, math.inf).argmin(-1)
            hit = hits > 0
            moved = (
                torch.einsum("uab,ub->ua", rot_after[ss, j], in_frame[torch.arange(xs.shape[0]), j])
                + pos_after[ss, j]
            )
            pred_flow = torch.where(hit[:, None], moved - xs, torch.zeros_like(xs))
            errors.append((true_flow[start : start + step] - pred_flow).norm(dim=-1))
        return _scene_flow_mean(torch.cat(errors) if errors else x.new_zeros(0), s, b)


def _safe_rotations(quaternions: Tensor, mask: Tensor) -> Tensor:
    """(B, N, 3, 3) rotations of (B, N, 4) quaternions; padding gets the identity."""
    identity = torch.zeros_like(quaternions)
    identity[..., 3] = 1.0
    return quaternion_to_matrix(torch.where(mask[..., None], quaternions, identity))


def _scene_flow_mean(error: Tensor, scene: Tensor, num_scenes: int) -> Tensor:
    """(B,) mean of per-voxel errors (metres) per scene, in cm; NaN for a scene without voxels."""
    total = error.new_zeros(num_scenes).index_add(0, scene, error)
    count = torch.bincount(scene, minlength=num_scenes)
    mean = total / count.clamp_min(1).to(error.dtype) * CM
    return torch.where(count > 0, mean, torch.full_like(mean, math.nan))


def flow_error_gt(
    true_before: SceneBatch,
    true_after_positions: Tensor,
    true_after_quaternions: Tensor,
    pred_after_positions: Tensor,
    pred_after_quaternions: Tensor,
    grid: WorkspaceGrid | None = None,
) -> Tensor:
    """:func:`flow_error` when the predicted objects are the true ones (GT-SQPD-Net), cm (B,)."""
    return flow_error(
        true_before,
        true_after_positions,
        true_after_quaternions,
        true_before,
        pred_after_positions,
        pred_after_quaternions,
        grid,
    )
