"""Column evaluation of the penetration potential, for the repulsion loop (thesis §3.2).

:func:`potential_and_planar_gradient` gives the potential V of eq. 3.1.2 and its gradient with
respect to each object's planar pose (x, y, yaw), in closed form and without autograd: what
:func:`~sqpd.models.repulsion.repulse` descends when no graph is kept. It evaluates the same
depths as :func:`~sqpd.models.penetration.entry_depths` on the same voxels, but finds the voxels
of i that may lie inside j column by column, in closed form, instead of listing every voxel.

For upright objects (tilt 0, the common case) a column of i seen from j is vertical; only the
columns of i inside the bounding rectangle of j's footprint are visited, and the voxels of a
column that may lie inside j form the z-interval ``|z| < a3 (1 − g^(e2/e1))^(e1/2)`` of
eq. 2.1.2 at the column's (x, y) in j's frame. Pairs with a tilted object fall back to every
column of i, cut to the z-interval where the column's segment crosses j's bounding box. Both
culls are inflated by a relative slack, so they keep a superset of the voxels inside; the exact
per-voxel test ``log f < 0`` (that of :func:`~sqpd.models.penetration.inside_entries`) then
decides.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from sqpd.models.configs import Distance
from sqpd.models.geometry import _COORD_EPS, ColumnGrid, voxel_columns
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.scene import SceneBatch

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
        n = scene.max_objects
        scene_of, slot_of, index = scene.packed_index()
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

        The same pairs as :meth:`~sqpd.models.penetration.FlatObjects.candidate_pairs`;
        positions (M, 3), metres.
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
    # The column's base in j's frame, with the arithmetic of penetration._column_segments, so
    # that the voxel centres, and so every inside test and depth, are those of the voxel path.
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
    """δ_p of points inside j, as :func:`~sqpd.models.penetration.inside_entries` then
    :func:`~sqpd.models.penetration.entry_depths` compute it.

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
    """The potential V (B,) of :func:`~sqpd.models.penetration.penetration_potential` and its
    planar gradient, analytic.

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
