"""Penetration between superquadric objects, measured on object-centric voxels (thesis §3.1).

For every ordered pair (i, j) of objects in a scene, the voxels of i are mapped into j's frame
and their penetration distance δ_p into j is evaluated. The penetration potential of eq. 3.1.2
is ``V = Σ_i Σ_{j≠i} Σ_k δ_p(T_j⁻¹ T_i x_ik, s_j) d³``.

The work is ragged and vectorised: objects of all scenes are flattened into one list, voxels
into another, and pairs into a third, so there is no Python loop over scenes, objects, pairs or
voxels. A broad phase drops pairs whose bounding spheres (radius ‖a‖, which contains every
superquadric with exponents ≤ 2) do not overlap. The repulsion loop's closed-form evaluation
of the same potential and its planar gradient is :mod:`sqpd.models.columns`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.configs import Distance
from sqpd.models.geometry import (
    VoxelGrid,
    log_implicit_function,
    normalized_distance,
    radial_distance,
    voxelize_batch,
)
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.scene import SceneBatch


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
        scene_of, slot_of, index = scene.packed_index()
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
