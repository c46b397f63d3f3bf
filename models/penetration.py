"""Penetration between superquadric objects, measured on object-centric voxels (thesis §3.1).

For every ordered pair (i, j) of objects in a scene, the voxels of i are mapped into j's frame
and their penetration distance δ_p into j is evaluated. The penetration potential of eq. 3.1.2
is ``V = Σ_i Σ_{j≠i} Σ_k δ_p(T_j⁻¹ T_i x_ik, s_j) d³``.

The work is ragged and vectorised: objects of all scenes are flattened into one list, voxels
into another, and pairs into a third, so there is no Python loop over scenes, objects, pairs or
voxels. A broad phase drops pairs whose bounding spheres (radius ‖a‖, which contains every
superquadric with exponents ≤ 2) do not overlap.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Literal

import torch
from torch import Tensor

from sqpd.models.geometry import (
    _COORD_EPS,
    ColumnGrid,
    VoxelGrid,
    log_implicit_function,
    normalized_distance,
    radial_distance,
    voxel_columns,
    voxelize_batch,
)
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.scene import SceneBatch

Distance = Literal["radial", "normalized"]
"""How δ_p measures depth: the thesis's radial distance (eq. 2.1.3) or
:func:`~sqpd.models.geometry.normalized_distance` (its first-order Euclidean correction)."""


@dataclass(frozen=True)
class FlatObjects:
    """The real objects of a :class:`SceneBatch`, flattened, with their voxels.

    Attributes:
        scene: (M,) scene index of each object.
        slot: (M,) position of each object within its scene.
        index: (B, N) flat object index of each slot, −1 for padding.
        sizes: (M, 3) half-lengths, metres. exponents: (M, 2).
        radius: (M,) bounding-sphere radius ‖a‖, metres.
        grid: the objects' voxels, by column.
        voxel_count: (M,) voxels per object.
    """

    scene: Tensor
    slot: Tensor
    index: Tensor
    sizes: Tensor
    exponents: Tensor
    radius: Tensor
    grid: VoxelGrid
    voxel_count: Tensor

    @staticmethod
    def from_scene(scene: SceneBatch, voxel_size: float) -> FlatObjects:
        """Flatten ``scene``'s real objects and voxelise them at ``voxel_size`` metres."""
        b, n = scene.mask.shape
        scene_of, slot_of = scene.mask.nonzero(as_tuple=True)
        index = torch.full((b, n), -1, dtype=torch.long)
        index[scene_of, slot_of] = torch.arange(scene_of.shape[0])
        sizes = scene.sizes[scene_of, slot_of]
        exponents = scene.exponents[scene_of, slot_of]
        grid = voxelize_batch(sizes, exponents, voxel_size)
        return FlatObjects(
            scene=scene_of,
            slot=slot_of,
            index=index,
            sizes=sizes,
            exponents=exponents,
            radius=sizes.detach().norm(dim=-1),
            grid=grid,
            voxel_count=grid.voxel_counts(),
        )

    @property
    def voxel_size(self) -> float:
        return self.grid.voxel_size

    def all_pairs(self, active_scenes: Tensor | None = None) -> Tensor:
        """(P, 2) every ordered pair (i, j), i ≠ j, of objects in the same (active) scene."""
        return self._pairs(None, active_scenes)

    def candidate_pairs(self, positions: Tensor, active_scenes: Tensor | None = None) -> Tensor:
        """(P, 2) ordered pairs (i, j), i ≠ j, in the same scene, whose bounding spheres overlap.

        Args:
            positions: (M, 3) current object centres, metres.
            active_scenes: (B,) bool, or None for all scenes.
        """
        return self._pairs(positions, active_scenes)

    def _pairs(self, positions: Tensor | None, active_scenes: Tensor | None) -> Tensor:
        return _broad_phase(self.index, self.radius, positions, active_scenes)


def _broad_phase(
    index: Tensor, radius: Tensor, positions: Tensor | None, active_scenes: Tensor | None
) -> Tensor:
    """(P, 2) ordered pairs (i, j), i ≠ j, of one (active) scene with overlapping spheres.

    Args:
        index: (B, N) flat object index of each slot, −1 for padding.
        radius: (M,) bounding-sphere radii, metres.
        positions: (M, 3) object centres, metres, or None to keep every pair.
        active_scenes: (B,) bool, or None for all scenes.
    """
    n = index.shape[1]
    valid = index >= 0
    pair_ok = valid[:, :, None] & valid[:, None, :] & ~torch.eye(n, dtype=torch.bool)
    if active_scenes is not None:
        pair_ok &= active_scenes[:, None, None]
    if positions is not None:
        safe = index.clamp_min(0)
        p = positions.detach()[safe]
        r = radius[safe]
        pair_ok &= (p[:, :, None] - p[:, None, :]).norm(dim=-1) < r[:, :, None] + r[:, None, :]
    bb, ii, jj = pair_ok.nonzero(as_tuple=True)
    return torch.stack((index[bb, ii], index[bb, jj]), dim=-1)


@dataclass(frozen=True)
class PairEntries:
    """The voxels of i to test against j, for ordered pairs (i, j), grouped by column.

    A column of i seen from j is a segment: its voxel centres are ``base + z · axis`` with
    ``base = T_j⁻¹ T_i (x, y, 0)`` and ``axis = R_jᵀ R_i e_z``. Transforming once per column and
    then one multiply-add per voxel is much cheaper than a 3 × 3 transform per voxel.

    Attributes:
        penetrator: (C,) flat index of object i of each column entry.
        penetrated: (C,) flat index of object j.
        column: (C,) column index into the grid.
        entry_column: (E,) the column entry of each voxel entry.
        voxel: (E,) voxel index into the grid's points.
    """

    penetrator: Tensor
    penetrated: Tensor
    column: Tensor
    entry_column: Tensor
    voxel: Tensor

    @staticmethod
    def expand(
        objects: FlatObjects,
        pairs: Tensor,
        rotations: Tensor | None = None,
        positions: Tensor | None = None,
    ) -> PairEntries:
        """The voxels of i for each pair (i, j) in ``pairs`` ((P, 2) long).

        With ``rotations`` (M, 3, 3) and ``positions`` (M, 3), a narrow phase first drops the
        columns of i that cannot reach j: j lies inside its box ``|x| ≤ a``, so a column whose
        segment misses that box has no voxel inside j.
        """
        grid = objects.grid
        i, j = pairs[:, 0], pairs[:, 1]
        counts = grid.object_column_count[i]
        pair_of = torch.repeat_interleave(torch.arange(pairs.shape[0]), counts)
        rank = torch.arange(pair_of.shape[0]) - (torch.cumsum(counts, 0) - counts)[pair_of]
        column = grid.object_column_first[i][pair_of] + rank
        ci, cj = i[pair_of], j[pair_of]
        if rotations is not None and positions is not None:
            with torch.no_grad():
                base, axis = _column_segments(grid, column, ci, cj, rotations, positions)
                reach = (grid.column_layers[column].to(base.dtype) - 0.5) * grid.voxel_size
                extent = axis.abs() * reach[:, None]
                near = (base.abs() <= objects.sizes[cj].detach() + extent).all(-1)
            column, ci, cj = column[near], ci[near], cj[near]
        per_column = 2 * grid.column_layers[column]
        entry_column = torch.repeat_interleave(torch.arange(column.shape[0]), per_column)
        first = torch.cumsum(per_column, 0) - per_column
        rank = torch.arange(entry_column.shape[0]) - first[entry_column]
        voxel = grid.column_first[column][entry_column] + rank
        return PairEntries(ci, cj, column, entry_column, voxel)

    def select(self, keep: Tensor) -> PairEntries:
        """The voxel entries where ``keep`` ((E,) bool) holds, and only their columns."""
        entry_column = self.entry_column[keep]
        used, remap = torch.unique(entry_column, return_inverse=True)
        return PairEntries(
            self.penetrator[used], self.penetrated[used], self.column[used], remap,
            self.voxel[keep],
        )  # fmt: skip

    @property
    def voxel_penetrator(self) -> Tensor:
        """(E,) object i of each voxel entry."""
        return self.penetrator[self.entry_column]

    @property
    def voxel_penetrated(self) -> Tensor:
        """(E,) object j of each voxel entry."""
        return self.penetrated[self.entry_column]


def _column_segments(
    grid: VoxelGrid,
    column: Tensor,
    penetrator: Tensor,
    penetrated: Tensor,
    rotations: Tensor,
    positions: Tensor,
) -> tuple[Tensor, Tensor]:
    """(C, 3) base and (C, 3) axis of each column of i in j's frame (see :class:`PairEntries`)."""
    r_i, r_j = rotations[penetrator], rotations[penetrated]
    xy = grid.column_xy[column]
    world = r_i[:, :, 0] * xy[:, :1] + r_i[:, :, 1] * xy[:, 1:] + positions[penetrator]
    offset = world - positions[penetrated]
    base = torch.einsum("cba,cb->ca", r_j, offset)
    axis = torch.einsum("cba,cb->ca", r_j, r_i[:, :, 2])
    return base, axis


def points_in_penetrated_frame(
    objects: FlatObjects, entries: PairEntries, rotations: Tensor, positions: Tensor
) -> Tensor:
    """Each entry's voxel of i, in the frame of j: ``T_j⁻¹ T_i x_ik``.

    Args:
        objects: flattened objects and voxels.
        entries: the (pair, voxel) entries.
        rotations: (M, 3, 3) world rotations of the objects.
        positions: (M, 3) world positions, metres.

    Returns:
        (E, 3) points in the penetrated object's frame, metres.
    """
    base, axis = _column_segments(
        objects.grid, entries.column, entries.penetrator, entries.penetrated, rotations, positions
    )
    z = objects.grid.points[entries.voxel, 2:]
    return base[entries.entry_column] + z * axis[entries.entry_column]


def inside_entries(
    objects: FlatObjects, entries: PairEntries, rotations: Tensor, positions: Tensor
) -> Tensor:
    """(E,) bool: the entries whose voxel centre lies strictly inside the penetrated object."""
    with torch.no_grad():
        local = points_in_penetrated_frame(objects, entries, rotations, positions)
        j = entries.voxel_penetrated
        return log_implicit_function(local, objects.sizes[j], objects.exponents[j]) < 0


def entry_depths(
    objects: FlatObjects,
    entries: PairEntries,
    rotations: Tensor,
    positions: Tensor,
    distance: Distance = "normalized",
) -> Tensor:
    """(E,) penetration distance δ_p (eq. 3.1.1, metres) of each entry's voxel into j."""
    local = points_in_penetrated_frame(objects, entries, rotations, positions)
    j = entries.voxel_penetrated
    measure = normalized_distance if distance == "normalized" else radial_distance
    return torch.relu(-measure(local, objects.sizes[j], objects.exponents[j]))


def _flat_poses(scene: SceneBatch, objects: FlatObjects) -> tuple[Tensor, Tensor]:
    rotations = quaternion_to_matrix(scene.quaternions[objects.scene, objects.slot])
    return rotations, scene.positions[objects.scene, objects.slot]


def penetration_potential(
    scene: SceneBatch, voxel_size: float, distance: Distance = "normalized"
) -> Tensor:
    """The penetration potential V of eq. 3.1.2 for each scene, differentiable in the poses.

    Dense over all ordered pairs and all voxels (no culling): the reference the repulsion's
    culled evaluation must agree with, and the function the gradient tests check.

    Args:
        scene: the scenes (world frame, metres, quaternions x, y, z, w).
        voxel_size: voxel edge ``d``, metres.
        distance: the depth measure of δ_p.

    Returns:
        (B,) potentials, m⁴ (metres of depth times m³ of volume).
    """
    objects = FlatObjects.from_scene(scene, voxel_size)
    rotations, positions = _flat_poses(scene, objects)
    entries = PairEntries.expand(objects, objects.all_pairs())
    depth = entry_depths(objects, entries, rotations, positions, distance)
    potential = positions.new_zeros(scene.num_scenes)
    scene_of = objects.scene[entries.voxel_penetrator]
    return potential.index_add(0, scene_of, depth * voxel_size**3)


@dataclass(frozen=True)
class PenetrationReport:
    """Penetration of each object of each scene, measured on voxel centres.

    Attributes:
        ratio: (B, N) fraction in [0, 1] of each object's voxels inside any other object; 0 for
            padding.
        max_depth: (B, N) deepest penetration distance (metres) of the object's voxels into any
            other object, or of any other object's voxels into it; 0 for padding.
    """

    ratio: Tensor
    max_depth: Tensor

    def scene_ratio(self, mask: Tensor) -> Tensor:
        """(B,) penetration ratio of each scene: the mean of its objects' ratios (§4.3)."""
        return (self.ratio * mask).sum(-1) / mask.sum(-1).clamp_min(1)

    def scene_max_depth(self) -> Tensor:
        """(B,) deepest penetration in each scene, metres."""
        return self.max_depth.amax(-1)


@dataclass(frozen=True)
class PenetrationMeasure:
    """How every reported penetration figure is measured: the service's answers and the tables of
    ``sqpd eval`` use the same one (:data:`MEASUREMENT`), so a ratio means the same everywhere.

    Attributes:
        voxel_size: voxel edge of the object-centric voxels, metres. The ratio's error grows with
            it: within 1e-4 of the exact ratio at 1 mm, up to a third high for a 5 mm-deep
            contact at 2 mm, more at 5 mm (a coarse, unbiased count); 5 mm is what a request can
            afford (about 5 ms for four objects on one thread, against 57 ms at 2 mm).
        distance: the depth measure of ``max_depth``, fixed here rather than taken from the
            repulsion's own setting, so the figure does not change with the algorithm's choice.
    """

    voxel_size: float = 0.005
    distance: Distance = "normalized"

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if self.distance not in ("radial", "normalized"):
            raise ValueError(f"distance must be 'radial' or 'normalized', got {self.distance!r}")

    def __call__(self, scene: SceneBatch) -> PenetrationReport:
        """The per-object report of ``scene`` (:func:`measure_penetration`)."""
        return measure_penetration(scene, self.voxel_size, self.distance)


#: The measurement of every reported penetration ratio and depth (service and evaluation).
MEASUREMENT = PenetrationMeasure()


def measure_penetration(
    scene: SceneBatch, voxel_size: float, distance: Distance = "normalized"
) -> PenetrationReport:
    """Penetration ratio (§4.3) and deepest penetration of every object, without gradients.

    Args:
        scene: the scenes (world frame, metres, quaternions x, y, z, w).
        voxel_size: voxel edge ``d``, metres; the ratio's error scales with it (1e-4 at 1 mm,
            up to a third of a shallow contact's ratio at 2 mm).
        distance: the depth measure for ``max_depth``.

    Returns:
        The per-object report.
    """
    with torch.no_grad():
        objects = FlatObjects.from_scene(scene, voxel_size)
        rotations, positions = _flat_poses(scene, objects)
        m = objects.sizes.shape[0]
        pairs = objects.candidate_pairs(positions)
        entries = PairEntries.expand(objects, pairs, rotations, positions)
        entries = entries.select(inside_entries(objects, entries, rotations, positions))
        depth = entry_depths(objects, entries, rotations, positions, distance)
        hit = torch.zeros(objects.grid.points.shape[0], dtype=torch.bool)
        hit[entries.voxel] = True
        hits = torch.zeros(m, dtype=positions.dtype).index_add(
            0, objects.grid.owner, hit.to(positions.dtype)
        )
        deepest = positions.new_zeros(m)
        deepest = deepest.scatter_reduce(0, entries.voxel_penetrator, depth, reduce="amax")
        deepest = deepest.scatter_reduce(0, entries.voxel_penetrated, depth, reduce="amax")
        ratio = scene.sizes.new_zeros(scene.mask.shape)
        max_depth = scene.sizes.new_zeros(scene.mask.shape)
        ratio[objects.scene, objects.slot] = hits / objects.voxel_count
        max_depth[objects.scene, objects.slot] = deepest
        return PenetrationReport(ratio=ratio, max_depth=max_depth)


def max_penetration_depth(
    sizes: Tensor,
    exponents: Tensor,
    positions: Tensor,
    quaternions: Tensor,
    voxel_size: float,
    distance: Distance = "normalized",
) -> Tensor:
    """Deepest penetration (metres) of each object of one scene into or by any other.

    Args:
        sizes: (N, 3) half-lengths, metres. exponents: (N, 2).
        positions: (N, 3) metres, world frame. quaternions: (N, 4) (x, y, z, w), world frame.
        voxel_size: voxel edge, metres.
        distance: the depth measure.

    Returns:
        (N,) depths, metres.
    """
    mask = torch.ones((1, sizes.shape[0]), dtype=torch.bool)
    scene = SceneBatch(sizes[None], exponents[None], positions[None], quaternions[None], mask)
    return measure_penetration(scene, voxel_size, distance).max_depth[0]


# ---------------------------------------------------------------------------------------------
# Column evaluation: no voxel lists, closed-form culling, analytic planar gradient.
#
# The functions below evaluate the same potential and depths as :func:`entry_depths` on the
# same voxels, but find the voxels of i that may lie inside j column by column, in closed form,
# instead of listing every voxel. For upright objects (tilt 0, the common case) a column of i
# seen from j is vertical; only the columns of i inside the bounding rectangle of j's footprint
# are visited, and the voxels of a column that may lie inside j form the z-interval
# ``|z| < a3 (1 − g^(e2/e1))^(e1/2)`` of eq. 2.1.2 at the column's (x, y) in j's frame. Pairs
# with a tilted object fall back to every column of i, cut to the z-interval where the column's
# segment crosses j's bounding box. Both culls are inflated by a relative slack, so they keep a
# superset of the voxels inside; the exact per-voxel test ``log f < 0`` of
# :func:`inside_entries` then decides. The gradient of V with respect to each object's planar
# pose (x, y, yaw) is computed in closed form.

#: Relative slack of the closed-form culls (float32 rounding of log f is ~1e-6).
_CULL_SLACK = 1e-3
#: Smallest magnitude of a direction component divided by in the culls.
_TINY = 1e-12

# Columns of the per-object shape table (see :func:`_shape_table`).
_A, _LOG_A, _TWO_E1, _TWO_E2, _RATIO, _HALF_E1 = 0, 3, 6, 7, 8, 9


def _shape_table(sizes: Tensor, exponents: Tensor) -> Tensor:
    """(M, 10) per object: a (3), log a (3), 2/e1, 2/e2, e2/e1, e1/2."""
    e1, e2 = exponents[:, 0], exponents[:, 1]
    scalars = torch.stack((2.0 / e1, 2.0 / e2, e2 / e1, 0.5 * e1), dim=-1)
    return torch.cat((sizes, torch.log(sizes), scalars), dim=-1)


@dataclass(frozen=True)
class ColumnObjects:
    """The real objects of a :class:`SceneBatch`, flattened, with their voxel columns only.

    Attributes:
        scene: (M,) scene of each object. slot: (M,) its position within the scene.
        index: (B, N) flat object index of each slot, −1 for padding.
        sizes: (M, 3) half-lengths, metres (detached). exponents: (M, 2) (detached).
        columns: the objects' voxel columns (see :class:`~sqpd.models.geometry.ColumnGrid`).
        shape: (M, 10) derived shape constants (see :func:`_shape_table`).
        reach: (M, 3) half-lengths inflated by the cull slack, metres.
        offset: (M, 2) ``h − 1/2`` of the column grid (float). top: (M, 2) ``2h − 1`` (float).
        pair_ok: (B, N, N) bool, slot pairs (i, j), i ≠ j, of real objects.
        radius_sum: (B, N, N) sums of the bounding-sphere radii ‖a‖, metres.
    """

    scene: Tensor
    slot: Tensor
    index: Tensor
    sizes: Tensor
    exponents: Tensor
    columns: ColumnGrid
    shape: Tensor
    reach: Tensor
    offset: Tensor
    top: Tensor
    pair_ok: Tensor
    radius_sum: Tensor

    @staticmethod
    def from_scene(scene: SceneBatch, voxel_size: float) -> ColumnObjects:
        """Flatten ``scene``'s real objects and lay out their columns at ``voxel_size`` metres."""
        b, n = scene.mask.shape
        scene_of, slot_of = scene.mask.nonzero(as_tuple=True)
        index = torch.full((b, n), -1, dtype=torch.long)
        index[scene_of, slot_of] = torch.arange(scene_of.shape[0])
        sizes = scene.sizes[scene_of, slot_of].detach()
        exponents = scene.exponents[scene_of, slot_of].detach()
        columns = voxel_columns(sizes, exponents, voxel_size)
        half = columns.half.to(sizes.dtype)
        valid = index >= 0
        radius = sizes.norm(dim=-1)[index.clamp_min(0)]
        return ColumnObjects(
            scene=scene_of,
            slot=slot_of,
            index=index,
            sizes=sizes,
            exponents=exponents,
            columns=columns,
            shape=_shape_table(sizes, exponents),
            reach=sizes * (1 + 2 * _CULL_SLACK) + _CULL_SLACK * voxel_size,
            offset=half - 0.5,
            top=2 * half - 1,
            pair_ok=valid[:, :, None] & valid[:, None, :] & ~torch.eye(n, dtype=torch.bool),
            radius_sum=radius[:, :, None] + radius[:, None, :],
        )

    def candidate_pairs(self, positions: Tensor, active_scenes: Tensor | None = None) -> Tensor:
        """(P, 2) pairs (i, j) of (active) scenes with overlapping bounding spheres.

        The same pairs as :meth:`FlatObjects.candidate_pairs`; positions (M, 3), metres.
        """
        p = positions[self.index.clamp_min(0)]
        ok = self.pair_ok & ((p[:, :, None] - p[:, None, :]).norm(dim=-1) < self.radius_sum)
        if active_scenes is not None:
            ok &= active_scenes[:, None, None]
        bb, ii, jj = ok.nonzero(as_tuple=True)
        return torch.stack((self.index[bb, ii], self.index[bb, jj]), dim=-1)


def upright_objects(rotations: Tensor) -> Tensor:
    """(M,) bool: rotations (M, 3, 3) that are exactly a turn about z (their z-axis is e_z)."""
    return (rotations[:, :2, 2] == 0).all(-1) & (rotations[:, 2, :2] == 0).all(-1)


def _expand(counts: Tensor) -> tuple[Tensor, Tensor]:
    """For (K,) non-negative counts: the owner k (T,) of each of T = Σ counts items, its rank."""
    if counts.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty
    ends = torch.cumsum(counts, 0)
    total = int(ends[-1])
    owner = torch.repeat_interleave(counts, output_size=total)
    return owner, torch.arange(total) - (ends - counts)[owner]


def _index_range(
    low: Tensor, high: Tensor, offset: Tensor, top: Tensor, d: float
) -> tuple[Tensor, Tensor]:
    """First and last k in [0, top] with centre ``(k − offset) d`` in [low, high] (metres).

    All arguments and results are float tensors of one shape; ``last < first`` when there is
    none. For a grid of 2h cells centred at ``(k − h + 1/2) d``: offset = h − 1/2, top = 2h − 1.
    """
    first = torch.ceil(low / d + offset).clamp_min(0)
    last = torch.minimum(torch.floor(high / d + offset), top)
    return first, last


@dataclass(frozen=True)
class ColumnCandidates:
    """Columns of i to test against j, each cut to the voxels that may lie inside j.

    Candidate r = 0 … count − 1 of a column is the voxel at ``base + z · axis`` in j's frame,
    ``z = (start + r) d``.

    Attributes:
        pair: (C,) index of the column's pair (i, j) in the pair list.
        base: (C, 3) ``T_j⁻¹ T_i (x, y, 0)``, metres.
        axis: (C, 3) ``R_jᵀ R_i e_z``, or None where every pair is upright (axis e_z).
        start: (C,) float, ``k − n + 1/2`` of the first candidate (n: the column's layers).
        count: (C,) long, number of candidates (≥ 0).
        shape: (C, 10) j's shape constants (:func:`_shape_table`).
    """

    pair: Tensor
    base: Tensor
    axis: Tensor | None
    start: Tensor
    count: Tensor
    shape: Tensor

    def with_axis(self) -> ColumnCandidates:
        """The same candidates with ``axis`` filled in."""
        if self.axis is not None:
            return self
        axis = self.base.new_tensor([0.0, 0.0, 1.0]).expand_as(self.base)
        return replace(self, axis=axis)

    @staticmethod
    def cat(parts: list[ColumnCandidates]) -> ColumnCandidates:
        """The candidates of all ``parts``, in order (their ``pair`` indices are kept)."""
        filled = [c.with_axis() for c in parts]
        return ColumnCandidates(
            *(torch.cat([getattr(c, f.name) for c in filled]) for f in fields(ColumnCandidates))
        )


def _layer_range(low: Tensor, high: Tensor, layers: Tensor, d: float) -> tuple[Tensor, Tensor]:
    """``start`` and ``count`` (see :class:`ColumnCandidates`) of the voxels of columns with
    (C,) ``layers`` whose z (metres, column frame) lies in [low, high]."""
    n = layers.to(low.dtype)
    first, last = _index_range(low, high, n - 0.5, 2 * n - 1, d)
    return first - n + 0.5, (last - first + 1).clamp_min(0).long()


def upright_candidates(
    objects: ColumnObjects, pairs: Tensor, rotations: Tensor, positions: Tensor
) -> ColumnCandidates:
    """Candidates of pairs (P, 2) whose two objects are upright (see :func:`upright_objects`).

    The columns of i visited are those whose centre lies in the axis-aligned (in i's frame)
    bounding rectangle of j's inflated footprint ``|x_j| ≤ a1``, ``|y_j| ≤ a2``; each is cut to
    the z-interval inside j. Rotations (M, 3, 3) and positions (M, 3), metres, world frame.
    """
    grid, d = objects.columns, objects.columns.voxel_size
    i, j = pairs[:, 0], pairs[:, 1]
    planar = rotations[:, :2, :2]
    r_it, r_j = planar[i].transpose(1, 2), planar[j]
    centre = torch.bmm(r_it, (positions[j] - positions[i])[:, :2, None])[..., 0]  # i's frame
    width = (torch.bmm(r_it, r_j).abs() * objects.reach[j][:, None, :2]).sum(-1)
    offset = objects.offset[i]
    first, last = _index_range(centre - width, centre + width, offset, objects.top[i], d)
    span = (last - first + 1).clamp_min(0).long()
    pair, rank = _expand(span[:, 0] * span[:, 1])
    rows = span[:, 1][pair]
    index = first.long()[pair] + torch.stack((rank // rows, rank % rows), dim=-1)
    ny = 2 * grid.half[i, 1]
    column = (grid.first[i] * 1)[pair] + index[:, 0] * ny[pair] + index[:, 1]
    xy = (index.to(positions.dtype) - offset[pair]) * d
    # The column's base in j's frame, with the arithmetic of :func:`_column_segments`, so that
    # the voxel centres, and so every inside test and depth, are those of the voxel path.
    r_ic, r_jc = rotations[i][pair], rotations[j][pair]
    world = r_ic[:, :, 0] * xy[:, :1] + r_ic[:, :, 1] * xy[:, 1:] + positions[i][pair]
    base = torch.einsum("cba,cb->ca", r_jc, world - positions[j][pair])
    base_xy = base[:, :2]
    shape = objects.shape[j][pair]
    log_ratio = torch.log(base_xy.abs().clamp_min(_COORD_EPS)) - shape[:, _LOG_A : _LOG_A + 2]
    scaled = shape[:, _TWO_E2, None] * log_ratio
    radial = torch.exp(shape[:, _RATIO] * torch.logaddexp(scaled[:, 0], scaled[:, 1]))
    height = shape[:, _A + 2] * (1 + _CULL_SLACK - radial).clamp_min(0).pow(shape[:, _HALF_E1])
    base_z = base[:, 2]
    start, count = _layer_range(-height - base_z, height - base_z, grid.layers[column], d)
    return ColumnCandidates(pair, base, None, start, count, shape)


def tilted_candidates(
    objects: ColumnObjects, pairs: Tensor, rotations: Tensor, positions: Tensor
) -> ColumnCandidates:
    """Candidates of any pairs (P, 2): every column of i, cut to j's (inflated) bounding box.

    Rotations (M, 3, 3) and positions (M, 3), metres, world frame.
    """
    grid, d = objects.columns, objects.columns.voxel_size
    i, j = pairs[:, 0], pairs[:, 1]
    half = grid.half[i]
    pair, rank = _expand(4 * half[:, 0] * half[:, 1])
    ny = 2 * half[pair, 1]
    index = torch.stack((rank // ny, rank % ny), dim=-1)
    xy = (index.to(positions.dtype) - objects.offset[i][pair]) * d
    layers = grid.layers[grid.first[i][pair] + rank]
    r_i, r_j = rotations[i][pair], rotations[j][pair]
    world = r_i[:, :, 0] * xy[:, :1] + r_i[:, :, 1] * xy[:, 1:] + positions[i][pair]
    base = torch.einsum("cba,cb->ca", r_j, world - positions[j][pair])
    axis = torch.einsum("cba,cb->ca", r_j, r_i[:, :, 2])
    reach = objects.reach[j][pair]
    step = torch.where(axis >= 0, axis.clamp_min(_TINY), axis.clamp_max(-_TINY))
    ends = torch.stack(((-reach - base) / step, (reach - base) / step))
    start, count = _layer_range(ends.amin(0).amax(-1), ends.amax(0).amin(-1), layers, d)
    return ColumnCandidates(pair, base, axis, start, count, objects.shape[j][pair])


def column_candidates(
    objects: ColumnObjects, pairs: Tensor, rotations: Tensor, positions: Tensor, upright: Tensor
) -> tuple[Tensor, ColumnCandidates]:
    """Candidates of all pairs (P, 2); returns the pairs reordered (upright pairs first).

    ``upright`` (M,) bool marks upright objects (:func:`upright_objects`); the candidates'
    ``pair`` indexes the returned pairs.
    """
    straight = upright[pairs[:, 0]] & upright[pairs[:, 1]]
    if bool(straight.all()):
        return pairs, upright_candidates(objects, pairs, rotations, positions)
    first, second = pairs[straight], pairs[~straight]
    rest = tilted_candidates(objects, second, rotations, positions)
    parts = [
        upright_candidates(objects, first, rotations, positions),
        replace(rest, pair=rest.pair + first.shape[0]),
    ]
    return torch.cat((first, second)), ColumnCandidates.cat(parts)


def candidate_points(candidates: ColumnCandidates, d: float) -> tuple[Tensor, Tensor, Tensor]:
    """The candidate voxels: (E,) pair index, (E, 3) centre in j's frame (metres), (E, 10)
    j's shape constants."""
    c = candidates
    entry, rank = _expand(c.count)
    z = (c.start[entry] + rank.to(c.start.dtype)) * d
    if c.axis is None:
        points = c.base[entry]
        points[:, 2] += z
    else:
        points = c.base[entry] + z[:, None] * c.axis[entry]
    return c.pair[entry], points, c.shape[entry]


@dataclass(frozen=True)
class DepthTerms:
    """δ_p of candidate voxels (:func:`voxel_depths`) with the intermediates of its gradient.

    Attributes:
        depth: (E,) δ_p, metres; 0 for voxels outside j.
        active: (E,) bool, voxels inside j with δ_p > 0 (the ones with a gradient).
        points: (E, 3) q, metres, j's frame. shape: (E, 10) j's constants.
        The rest (E,) or (E, k): c = max(|q|, ε), ‖c‖, the surface radius ‖c‖/F, the logaddexp
        weight w, the softmax of the xy terms, ĝ = ∇_c log F, cos φ, δ_s, the box depth, and
        the depth measure.
    """

    depth: Tensor
    active: Tensor
    points: Tensor
    shape: Tensor
    clamped: Tensor
    norm: Tensor
    surface: Tensor
    weight: Tensor
    softmax: Tensor
    gradient_f: Tensor
    cosine: Tensor
    radial: Tensor
    box: Tensor
    distance: Distance


def voxel_depths(points: Tensor, shape: Tensor, distance: Distance = "normalized") -> DepthTerms:
    """δ_p of points inside j, as :func:`inside_entries` then :func:`entry_depths` compute it.

    Args:
        points: (E, 3) voxel centres in the penetrated object's frame, metres.
        shape: (E, 10) its shape constants (:func:`_shape_table`).
        distance: the depth measure.

    Returns:
        The depths (0 where ``log f ≥ 0``) and the terms for :func:`voxel_depth_gradient`.
    """
    # The operations of log_implicit_function and normalized_distance, in their order, so that
    # the values are those of the voxel path bit for bit (the box cap makes the gradient jump
    # where the estimate and the box depth tie, so a last-bit change can move a result).
    magnitude = points.abs()
    clamped = magnitude.clamp_min(_COORD_EPS)
    log_ratio = torch.log(clamped) - shape[:, _LOG_A : _LOG_A + 3]
    scaled_xy = shape[:, _TWO_E2, None] * log_ratio[:, :2]
    scaled_x, scaled_y = scaled_xy.unbind(-1)
    top = torch.maximum(scaled_x, scaled_y)  # logsumexp over the pair, as torch computes it
    log_xy = torch.log(torch.exp(scaled_x - top) + torch.exp(scaled_y - top)) + top
    term_xy = shape[:, _RATIO] * log_xy
    term_z = shape[:, _TWO_E1] * log_ratio[:, 2]
    log_f = torch.logaddexp(term_xy, term_z)
    square = (clamped * clamped).sum(-1)
    norm = torch.sqrt(square)
    surface = torch.exp(0.5 * torch.log(square) - shape[:, _HALF_E1] * log_f)
    radial = norm - surface
    weight = torch.sigmoid(term_xy - term_z)
    soft = torch.softmax(scaled_xy, dim=-1)
    grad_f = torch.cat((weight[:, None] * soft, (1 - weight)[:, None]), dim=-1) / clamped
    cosine = 1.0 / (norm * grad_f.norm(dim=-1))
    box = (shape[:, _A : _A + 3] - magnitude).amin(-1).clamp_min(0.0)
    if distance == "normalized":
        depth = torch.minimum((-(radial * cosine)).clamp_min(0.0), box)
    else:
        depth = (-radial).clamp_min(0.0)
    depth = torch.where(log_f < 0, depth, 0.0)
    return DepthTerms(
        depth, depth > 0, points, shape, clamped, norm, surface, weight, soft, grad_f, cosine,
        radial, box, distance,
    )  # fmt: skip


def voxel_depth_gradient(terms: DepthTerms) -> Tensor:
    """(E, 3) ∂δ_p/∂q of each voxel (q: its centre in j's frame), 0 where δ_p is 0.

    With c = max(|q|, ε), N = ‖c‖, F = f^(e1/2) and ĝ = ∇_c log F (``gradient_f``):
    ``∂δ_s/∂c = c/N (1 − 1/F) + (N/F) ĝ``; the normalised estimate ``δ_s cos φ`` with
    ``cos φ = 1/(N ‖ĝ‖)`` adds ``−δ_s cos φ (c/N² + ∂ log‖ĝ‖/∂c)``; where the box cap
    ``min_k (a_k − |q_k|)`` is the depth its gradient is ``−sign(q_k)`` on the minimal axis. Ties
    are split as autograd splits them (``maximum``: halves; ``amin``: evenly).
    """
    t = terms
    q, c, n = t.points, t.clamped, t.norm[:, None]
    sign = torch.sign(q)
    through = torch.where(c > _COORD_EPS, sign, 0.0)  # d|q|/dq where the clamp passes it
    surface = t.surface[:, None]
    d_radial = c / n * (1 - surface / n) + surface * t.gradient_f
    if t.distance == "radial":
        return torch.where(t.active[:, None], -through * d_radial, 0.0)
    g2 = t.gradient_f * t.gradient_f
    w, soft = t.weight[:, None], t.softmax
    # h = ∂(‖ĝ‖²/2)/∂ log c, from ĝ_xy = w softmax_xy / c_xy and ĝ_z = (1 − w) / c_z.
    k1 = t.shape[:, _TWO_E1, None] * ((1 - w) * g2[:, :2].sum(-1, keepdim=True) - w * g2[:, 2:])
    k2 = t.shape[:, _TWO_E2, None] * (g2[:, :1] * soft[:, 1:] - g2[:, 1:2] * soft[:, :1])
    h = torch.cat((k1 * soft + torch.cat((k2, -k2), dim=-1), -k1), dim=-1) - g2
    d_log_norm = c / (n * n) + h / (g2.sum(-1, keepdim=True) * c)
    d_estimate = t.cosine[:, None] * (d_radial - t.radial[:, None] * d_log_norm)
    grad = -through * d_estimate
    estimate = t.radial * t.cosine
    capped = t.active & (estimate <= -t.box)
    if bool(capped.any()):
        share = torch.where(estimate == -t.box, 0.5, 0.0)[:, None]
        slack = t.shape[:, _A : _A + 3] - q.abs()
        ties = (slack == slack.amin(-1, keepdim=True)).to(q.dtype)
        d_box = -sign * ties / ties.sum(-1, keepdim=True)
        grad = torch.where(capped[:, None], share * grad + (1 - share) * d_box, grad)
    return torch.where(t.active[:, None], grad, 0.0)


def planar_gradient(
    pairs: Tensor,
    rotations: Tensor,
    positions: Tensor,
    voxel_pair: Tensor,
    points: Tensor,
    gradient: Tensor,
    count: int,
) -> Tensor:
    """(M, 3) gradient of Σ_voxels δ_p w.r.t. each object's (x, y, yaw) (no unit, metres).

    A voxel of i at ``q = R_jᵀ (w − t_j)`` in j's frame with ∂δ_p/∂q = g has the world gradient
    ``G = R_j g``; moving i by (x, y) moves q by ``R_jᵀ (x, y, 0)`` and turning i about z through
    its centre moves it by ``R_jᵀ (e_z × (w − t_i))``; j's motion acts with the opposite sign
    about t_j. So ∂/∂(x_i, y_i) = G_xy = −∂/∂(x_j, y_j), ∂/∂yaw_j = −[R_j (q × g)]_z and
    ∂/∂yaw_i = [R_j (q × g)]_z + [(t_j − t_i) × G]_z, summed per pair before rotating.

    Args:
        pairs: (P, 2) pairs (i, j). rotations: (M, 3, 3). positions: (M, 3), metres.
        voxel_pair: (E,) pair of each voxel. points: (E, 3) q, metres. gradient: (E, 3) g.
        count: M.
    """
    i, j = pairs[:, 0], pairs[:, 1]
    sums = points.new_zeros((pairs.shape[0], 6)).index_add_(
        0, voxel_pair, torch.cat((gradient, torch.linalg.cross(points, gradient)), dim=-1)
    )
    r_j = rotations[j]
    world = (r_j @ sums[:, :3, None])[..., 0]
    turn = (r_j[:, 2, :] * sums[:, 3:]).sum(-1, keepdim=True)
    lever = positions[j] - positions[i]
    arm = torch.linalg.cross(lever, world)[:, 2:]
    moved = torch.cat((world[:, :2], turn + arm, -world[:, :2], -turn), dim=-1)
    return points.new_zeros((count, 3)).index_add_(
        0, torch.cat((i, j)), moved.reshape(-1, 2, 3).transpose(0, 1).reshape(-1, 3)
    )


def potential_and_planar_gradient(
    scene: SceneBatch, voxel_size: float, distance: Distance = "normalized"
) -> tuple[Tensor, Tensor]:
    """The potential V (B,) of :func:`penetration_potential` and its planar gradient, analytic.

    Args:
        scene: the scenes (world frame, metres, quaternions x, y, z, w).
        voxel_size: voxel edge ``d``, metres.
        distance: the depth measure.

    Returns:
        (B,) potentials, m⁴, and (B, N, 3) ∂V/∂(x, y, yaw) of every object (m³, and m⁴ per
        radian for a turn about world z through the object's centre), 0 for padding.
    """
    with torch.no_grad():
        objects = ColumnObjects.from_scene(scene, voxel_size)
        rotations = quaternion_to_matrix(scene.quaternions[objects.scene, objects.slot])
        positions = scene.positions[objects.scene, objects.slot]
        pairs = objects.candidate_pairs(positions)
        pairs, candidates = column_candidates(
            objects, pairs, rotations, positions, upright_objects(rotations)
        )
        voxel_pair, points, shape = candidate_points(candidates, voxel_size)
        terms = voxel_depths(points, shape, distance)
        volume_element = voxel_size**3
        potential = positions.new_zeros(scene.num_scenes).index_add_(
            0, objects.scene[pairs[voxel_pair, 0]], terms.depth * volume_element
        )
        grad = planar_gradient(
            pairs, rotations, positions, voxel_pair, points, voxel_depth_gradient(terms),
            objects.sizes.shape[0],
        )  # fmt: skip
        out = positions.new_zeros((*scene.mask.shape, 3))
        out[objects.scene, objects.slot] = grad * volume_element
        return potential, out
