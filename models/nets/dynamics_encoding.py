"""Inputs, targets and loss of the SQPD-Net dynamics network (thesis §2.5.1, spec §1.3–1.9).

From a :class:`~sqpd.models.scene.SceneBatch` (world frame) and one push per scene this module
builds, for every object taken as the "ego", the network inputs ``x`` (13 rows × N object
columns) and ``a`` (5 entries), exactly as the official code does (spec §1.3–1.5), with one
change: heights enter relative to the table top, ``z − table_z``, so one model serves any table
height. A :class:`FrameAdapter` adds a constant to those heights for a network trained in
another frame (the official one: absolute z with its table top at 0.243 m).

Steps, per scene b, object j, push direction d = (cos φ, sin φ, 0):

1. **Canonical object frame** (spec §1.3). With R_j = (r₀ r₁ r₂) the object's axes in the world:
   the processed z-axis is ±r_k for the k with the largest |r_k · e_z| when the object is
   box-like (|e1 − e2| < 0.01), else ±r₂; its sign makes it point up. The processed x-axis is
   the remaining axis with the largest |r_k · d|, signed so that its dot with d is ≥ 0;
   y = z × x. This is R'_j = R_j P_j with P_j a signed permutation matrix of determinant +1
   (a rotation by multiples of 90° about the object's axes), and the half-lengths are permuted
   with it: a' = |P_jᵀ| a. The processed pose is T'_j = (R'_j, p_j).
2. **Planar frame** C_j = (Rz(ψ_j), (p_x, p_y, 0)) of T'_j = C_j U_j (spec §1.4,
   :func:`sqpd.models.poses.planar_split`).
3. **Ego-relative inputs** (spec §1.5), ego i, column c ↦ object order_i[c] (column 0 = the ego,
   then the other objects in index order): row 0 confidence, rows 1–3 the translation of
   C_i⁻¹ T'_j with the height replaced by ``p_j,z − table_z + height_offset``, rows 4–7 the
   quaternion (x, y, z, w, w ≥ 0) of the rotation of C_i⁻¹ T'_j, rows 8–12 a'₁ a'₂ a'₃ e₁ e₂.
   Padded objects' columns are all zero (confidence 0), and the rows of padded egos are all zero
   and flagged by ``ego_mask``. ``a`` = (C_i⁻¹ s)_{x,y}, ``s_z − table_z + height_offset``,
   cos(φ − ψ_i), sin(φ − ψ_i) for the push start s.

Applying a prediction (spec §1.7): T'_new = T'_old · M(Δx, Δy, Δθ) (right-multiplication, in the
ego's processed body frame). **Undoing the axis permutation**: the processed frame is the object
frame re-labelled by the fixed body rotation P (step 1), so the pose in the caller's original
axes is R_new = R'_new Pᵀ. The caller's sizes (a in the original axis order) therefore still
match the returned orientation. For boxes P permutes axes of equal exponents, for cylinders it
only turns about (or flips) the axis of symmetry, so the shape described is the same either way.

Geometry is computed in float64 on the CPU (B·N² small tensors; the axis choice should not
depend on the input precision); ``x`` and ``a`` are returned in the requested dtype.

Implementation: one inference encodes a handful of objects, so the cost is the number of tensor
operations, not their size (about 100 for any B and N, each a few microseconds). Every step is
therefore a few whole-batch operations: quaternion products and rotation matrices are matrix
products with fixed maps, the canonical frame is a code (two arg-maxes) that indexes tables of
P, the permutation of a and the quaternion of P (step 1), the planar yaw is the twist of the
processed quaternion, ψ = 2 atan(q'_z / q'_w) (step 2), and step 3 is one batched product of a
per-object table with one 20 × 15 matrix per ego (:func:`encode_push`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from sqpd.models.poses import matrix_to_quaternion, quaternion_to_matrix, yaw_matrix
from sqpd.models.scene import SceneBatch

#: Rows of ``x``: confidence, position (3), quaternion xyzw (4), a1 a2 a3, e1 e2.
FEATURE_DIM = 13
#: Entries of ``a``: start point (3), cos and sin of the push direction.
ACTION_DIM = 5
#: Official rule for "box-like" superquadrics whose vertical axis may be any of the three.
SYMMETRIC_EXPONENT_TOLERANCE = 0.01
#: Weight of the orientation term of the loss (spec §1.9).
ORIENTATION_WEIGHT = 0.1

_GEOMETRY = torch.float64

# The per-object table of encode_push: one row per object slot and one for the push, columns
#   0 confidence | 1–3 a (push: d_x, d_y, 0) | 4–5 e | 6–8 p (push: s) | 9–12 the input
#   quaternion | 13–15 a' | 16–19 q' (x, y, z, w),
# and the columns each ego's linear map T_i gives (ego frame; the feature rows, then the push
# direction): 0 confidence | 1–2 centre x, y | 3 height | 4–7 quaternion | 8–10 a' | 11–12 e |
# 13–14 push direction.
_TABLE_COLUMNS = 20
_MAPPED_COLUMNS = 15
_ORIGIN_XY = (6, 7)
_HEIGHT_COLUMN = 8
#: Columns of ``a``: start x, y (turned), start height, direction (turned).
_ACTION_COLUMNS = (1, 2, 3, 13, 14)
_HALF_PI = 1.5707963267948966


class _Constants(NamedTuple):
    """Fixed float64 CPU tensors of the encoding (built once, see :func:`_constants`).

    Attributes:
        identity: (4,) the identity quaternion (x, y, z, w).
        matrix_map: (16, 9) rotation-matrix entries (row-major) from the products q_a q_b
            (index 4a + b) of a unit quaternion, less ``matrix_base``.
        matrix_base: (9,) the constant part of those entries (the identity).
        hamilton: (16, 4) the Hamilton product p ⊗ q from the products p_a q_b (index 4a + b).
        projection_map: (2, 54) and ``projection_base`` (54,): the (9, 6) matrix D, flattened,
            with R_flat D = (r_k · d for k = 0, 1, 2; r_k · e_z for k = 0, 1, 2) for a
            horizontal d = (d_x, d_y, 0) and the row-major entries R_flat of R = (r₀ r₁ r₂).
        code_weights: (4,) long, the canonical code 12 k_z + 4 k_x + 2 [z flipped] + [x
            flipped] (:func:`_code`) from (k_z, k_x, z flipped, x flipped).
        axes: (36, 3, 3) the signed permutation P of each canonical code.
        order: (36, 3) long, the original axes that become the processed x, y, z axes.
        axes_product: (36, 4, 12) q M = (q ⊗ q_P, q, q ⊗ (P e_z, 0)) for a row vector q and
            the quaternion q_P of P: the processed orientation and the two quaternions whose
            combination turns q about the processed z-axis (:func:`apply_prediction`).
        turn_factors, turn_phases: (5,) the coefficients (1, cos ψ, sin ψ, cos ψ/2, sin ψ/2)
            of T_i are cos(ψ/2 · factor + phase).
        turn_map: (5, 300) T_i (20 × 15, flattened) from those coefficients.
        origin_xy: (20,) 1 in the centre's x, y columns of the table, else 0.
        height_column: (20,) 1 in the table's height (p_z) column, else 0.
        push_placement: (5, 20) places (s_x, s_y, s_z, d_x, d_y) in the push row.
        action_columns: (5,) long, :data:`_ACTION_COLUMNS`.
        quaternion_flip: (13,) −1 in the mapped quaternion's columns, else 1.
        sine_phase: (2,) (0, −π/2): cos(α + phase) = (cos α, sin α).
    """

    identity: Tensor
    matrix_map: Tensor
    matrix_base: Tensor
    hamilton: Tensor
    projection_map: Tensor
    projection_base: Tensor
    code_weights: Tensor
    axes: Tensor
    order: Tensor
    axes_product: Tensor
    turn_factors: Tensor
    turn_phases: Tensor
    turn_map: Tensor
    origin_xy: Tensor
    height_column: Tensor
    push_placement: Tensor
    action_columns: Tensor
    quaternion_flip: Tensor
    sine_phase: Tensor


def _bilinear_maps() -> tuple[Tensor, Tensor]:
    """``(matrix_map (16, 9), hamilton (16, 4))`` of :class:`_Constants`."""
    x, y, z, w = range(4)
    matrix = torch.zeros(16, 9, dtype=_GEOMETRY)
    # R = I + 2 (…): each entry is ±2 times a sum of two products q_a q_b.
    entries = (
        ((y, y, -2), (z, z, -2)), ((x, y, 2), (z, w, -2)), ((x, z, 2), (y, w, 2)),
        ((x, y, 2), (z, w, 2)), ((x, x, -2), (z, z, -2)), ((y, z, 2), (x, w, -2)),
        ((x, z, 2), (y, w, -2)), ((y, z, 2), (x, w, 2)), ((x, x, -2), (y, y, -2)),
    )  # fmt: skip
    for entry, pairs in enumerate(entries):
        for a, b, weight in pairs:
            matrix[4 * a + b, entry] = weight
    hamilton = torch.zeros(16, 4, dtype=_GEOMETRY)
    components = (
        ((w, x, 1), (x, w, 1), (y, z, 1), (z, y, -1)),
        ((w, y, 1), (x, z, -1), (y, w, 1), (z, x, 1)),
        ((w, z, 1), (x, y, 1), (y, x, -1), (z, w, 1)),
        ((w, w, 1), (x, x, -1), (y, y, -1), (z, z, -1)),
    )
    for component, quads in enumerate(components):
        for a, b, weight in quads:
            hamilton[4 * a + b, component] = weight
    return matrix, hamilton


def _canonical_tables(hamilton: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(axes (36, 3, 3), order (36, 3), axes_product (36, 4, 12))`` of :class:`_Constants`,
    indexed by the canonical code of :func:`_code` (codes with k_x = k_z are never produced and
    hold the identity)."""
    eye = torch.eye(3, dtype=_GEOMETRY)
    axes = eye.repeat(36, 1, 1)
    order = torch.tensor([0, 1, 2]).repeat(36, 1)
    for k_z in range(3):
        for k_x in set(range(3)) - {k_z}:
            for neg_z in (0, 1):
                for neg_x in (0, 1):
                    code = 12 * k_z + 4 * k_x + 2 * neg_z + neg_x
                    col_x = eye[k_x] * (-1.0 if neg_x else 1.0)
                    col_z = eye[k_z] * (-1.0 if neg_z else 1.0)
                    col_y = torch.linalg.cross(col_z, col_x)
                    axes[code] = torch.stack((col_x, col_y, col_z), dim=-1)
                    order[code] = torch.tensor([k_x, 3 - k_x - k_z, k_z])
    # q ⊗ p = q M(p) for row vectors q, with M(p)[a, k] = Σ_b hamilton[4a + b, k] p_b.
    z_axis = torch.cat((axes[..., 2], torch.zeros(36, 1, dtype=_GEOMETRY)), dim=-1)
    factors = torch.stack((matrix_to_quaternion(axes), z_axis), dim=1)  # (36, 2, 4)
    products = torch.einsum("abk,nfb->nfak", hamilton.view(4, 4, 4), factors)
    identity = torch.eye(4, dtype=_GEOMETRY).expand(36, 4, 4)
    return axes, order, torch.cat((products[:, 0], identity, products[:, 1]), dim=-1)


def _turn_map() -> Tensor:
    """(5, 20 · 15): T_i = Σ_k coefficient_k · map_k (see :class:`_Constants`). A 2-vector
    (u, v) turned by −α is (u cos α + v sin α, v cos α − u sin α)."""
    t = torch.zeros(5, _TABLE_COLUMNS, _MAPPED_COLUMNS, dtype=_GEOMETRY)
    for column, mapped in ((0, 0), (8, 3), (13, 8), (14, 9), (15, 10), (4, 11), (5, 12)):
        t[0, column, mapped] = 1.0  # copied as they are
    # (table u, v columns) → (mapped columns), coefficients (cos, sin) of the turning angle:
    # centre and push direction by −ψ; q' (x, y) and (z, w) times conj(yaw quaternion), which
    # turns (x, y) by −ψ/2 and (z, w) by +ψ/2 (i.e. (w, z) by −ψ/2).
    for (u, v), (mu, mv), (c, s) in (
        ((6, 7), (1, 2), (1, 2)),
        ((1, 2), (13, 14), (1, 2)),
        ((16, 17), (4, 5), (3, 4)),
        ((19, 18), (7, 6), (3, 4)),
    ):
        t[c, u, mu] = t[c, v, mv] = 1.0
        t[s, v, mu] = 1.0
        t[s, u, mv] = -1.0
    return t.reshape(5, _TABLE_COLUMNS * _MAPPED_COLUMNS)


def _indicator(size: int, *columns: int) -> Tensor:
    """(size,) float64: 1 at ``columns``, else 0."""
    t = torch.zeros(size, dtype=_GEOMETRY)
    t[list(columns)] = 1.0
    return t


@functools.cache
def _constants() -> _Constants:
    """The encoding's fixed tensors, as ordinary tensors even when first needed inside
    ``torch.inference_mode()``."""
    with torch.inference_mode(False):
        matrix, hamilton = _bilinear_maps()
        axes, order, axes_product = _canonical_tables(hamilton)
        projection = torch.zeros(3, 9, 6, dtype=_GEOMETRY)  # times d_x, times d_y, constant
        for k in range(3):
            projection[0, k, k] = projection[1, 3 + k, k] = projection[2, 6 + k, 3 + k] = 1.0
        placement = torch.zeros(5, _TABLE_COLUMNS, dtype=_GEOMETRY)
        for row, column in enumerate((6, 7, 8, 1, 2)):
            placement[row, column] = 1.0
        return _Constants(
            identity=torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=_GEOMETRY),
            matrix_map=matrix,
            matrix_base=torch.eye(3, dtype=_GEOMETRY).reshape(9),
            hamilton=hamilton,
            projection_map=projection[:2].reshape(2, 54),
            projection_base=projection[2].reshape(54),
            code_weights=torch.tensor([12, 4, 2, 1]),
            axes=axes,
            order=order,
            axes_product=axes_product,
            turn_factors=torch.tensor([0.0, 2.0, 2.0, 1.0, 1.0], dtype=_GEOMETRY),
            turn_phases=torch.tensor([0.0, 0.0, -_HALF_PI, 0.0, -_HALF_PI], dtype=_GEOMETRY),
            turn_map=_turn_map(),
            origin_xy=_indicator(_TABLE_COLUMNS, *_ORIGIN_XY),
            height_column=_indicator(_TABLE_COLUMNS, _HEIGHT_COLUMN),
            push_placement=placement,
            action_columns=torch.tensor(_ACTION_COLUMNS),
            quaternion_flip=1.0 - 2.0 * _indicator(FEATURE_DIM, 4, 5, 6, 7),
            sine_phase=torch.tensor([0.0, -_HALF_PI], dtype=_GEOMETRY),
        )


@dataclass(frozen=True)
class FrameAdapter:
    """How table-relative heights enter a network.

    Our networks read ``z − table_z`` (``height_offset = 0``). A network trained with absolute
    heights on a table at ``z0`` reads ``z − table_z + z0``; the official SQPD-Net one has
    ``z0 = 0.243`` m. Checkpoint sidecars store it as ``{"official_table_z": z0}``.

    Attributes:
        height_offset: metres added to every table-relative height (rows 3 of x and a).
    """

    height_offset: float = 0.0

    @classmethod
    def from_sidecar(cls, entry: Mapping[str, Any] | None) -> FrameAdapter:
        """The adapter of a sidecar's ``frame_adapter`` entry (``None`` or ``{}``: identity)."""
        if not entry:
            return cls()
        unknown = set(entry) - {"official_table_z"}
        if unknown:
            raise ValueError(f"unknown frame_adapter keys {sorted(unknown)}")
        value = entry.get("official_table_z")
        if value is None:
            return cls()
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ValueError(f"frame_adapter.official_table_z must be a number, got {value!r}")
        return cls(height_offset=float(value))

    def to_sidecar(self) -> dict[str, float] | None:
        """The sidecar entry (``None`` for the identity)."""
        return None if self.height_offset == 0.0 else {"official_table_z": self.height_offset}


@dataclass(frozen=True)
class DynamicsInputs:
    """Encoded network inputs of B scenes with N object slots (E = B·N egos, ego e = b·N + i).

    Attributes:
        x: (E, 13, N) per-ego scene features (see the module docstring).
        a: (E, 5) per-ego push.
        ego_mask: (E,) bool, True where the ego is a real object.
        rotation: (B, N, 3, 3) processed orientations R' = R P, world frame (float64, CPU).
        position: (B, N, 3) centres, world frame, m (float64, CPU).
        axes: (B, N, 3, 3) the signed permutations P (original → processed axes).
        sizes: (B, N, 3) processed half-lengths a', m (float64, CPU).
        planar_yaw: (B, N) yaw ψ of each object's planar frame C, rad, in [−π, π]
            (float64, CPU).
        object_mask: (B, N) bool (CPU).
        positions_in: (B, N, 3) the input positions (for padded objects), scene dtype/device.
        quaternions_in: (B, N, 4) the input quaternions, scene dtype/device.
        turn_basis: (B, N, 2, 4) the input orientation as a unit quaternion q (identity for
            padded objects) and q ⊗ (P e_z, 0), quaternions (x, y, z, w) (float64, CPU): turned
            by Δθ about its processed z-axis, the orientation in the original axes is
            cos(Δθ/2) q + sin(Δθ/2) q ⊗ (P e_z, 0). None: :func:`apply_prediction` derives it
            from ``rotation`` and ``axes``.
    """

    x: Tensor
    a: Tensor
    ego_mask: Tensor
    rotation: Tensor
    position: Tensor
    axes: Tensor
    sizes: Tensor
    planar_yaw: Tensor
    object_mask: Tensor
    positions_in: Tensor
    quaternions_in: Tensor
    turn_basis: Tensor | None = None

    def to(self, device: torch.device | str) -> DynamicsInputs:
        """The same inputs with ``x``, ``a`` and ``ego_mask`` on ``device``."""
        return replace(
            self, x=self.x.to(device), a=self.a.to(device), ego_mask=self.ego_mask.to(device)
        )


def _products(p: Tensor, q: Tensor) -> Tensor:
    """(M, 16) the products p_a q_b (index 4a + b) of (..., 4) p and q (M = their rows)."""
    return (p.unsqueeze(-1) * q.unsqueeze(-2)).reshape(-1, 16)


def _rotation_matrix(unit: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices of (..., 4) unit quaternions (x, y, z, w): the entries of
    :func:`sqpd.models.poses.quaternion_to_matrix`, computed with one matrix product."""
    c = _constants()
    flat = torch.addmm(c.matrix_base, _products(unit, unit), c.matrix_map)
    return flat.reshape(*unit.shape[:-1], 3, 3)


def _hamilton(p: Tensor, q: Tensor) -> Tensor:
    """(..., 4) Hamilton products p ⊗ q of (..., 4) quaternions (x, y, z, w); R(p ⊗ q) =
    R(p) R(q)."""
    return torch.mm(_products(p, q), _constants().hamilton).reshape(p.shape)


def _code(rotation: Tensor, exponents: Tensor, direction_xy: Tensor) -> Tensor:
    """(B, N) long canonical codes 12 k_z + 4 k_x + 2 [z flipped] + [x flipped] of the
    official canonical frame (module docstring, step 1; :func:`canonical_axes`).

    Args:
        rotation: (B, N, 3, 3) object orientations, world frame (columns = object axes), float64.
        exponents: (B, N, 2) e1, e2.
        direction_xy: (B, 2) unit horizontal push direction, world frame, float64.
    """
    b, n = rotation.shape[:2]
    c = _constants()
    d = torch.addmm(c.projection_base, direction_xy, c.projection_map).view(b, 9, 6)
    # (B, N, 6): r_k · d, then r_k · e_z (the world-z component of each object axis)
    along_up = torch.bmm(rotation.reshape(b, n, 9), d)
    magnitude = along_up.abs()
    symmetric = exponents.diff(dim=-1).abs() < SYMMETRIC_EXPONENT_TOLERANCE  # (B, N, 1)
    k_z = torch.where(symmetric, magnitude[..., 3:].argmax(-1, keepdim=True), 2)  # (B, N, 1)
    k_x = magnitude[..., :3].scatter(-1, k_z, -1.0).argmax(-1, keepdim=True)
    flipped = along_up.gather(-1, torch.cat((k_z + 3, k_x), dim=-1)) < 0  # (B, N, 2)
    return torch.cat((k_z, k_x, flipped), dim=-1) @ c.code_weights


def canonical_axes(
    rotation: Tensor, exponents: Tensor, direction_xy: Tensor
) -> tuple[Tensor, Tensor]:
    """The official canonical object frame (spec §1.3) as a signed axis permutation.

    Args:
        rotation: (B, N, 3, 3) object orientations, world frame (columns = object axes).
        exponents: (B, N, 2) e1, e2.
        direction_xy: (B, 2) unit horizontal push direction, world frame.

    Returns:
        ``(axes, order)``: (B, N, 3, 3) signed permutation matrices P with det +1 such that
        R' = R P is the processed orientation, and (B, N, 3) long indices (k_x, k_y, k_z) of the
        original axes that became the processed x, y, z axes (so a' = a[order]).
    """
    c = _constants()
    code = _code(rotation.to(_GEOMETRY), exponents, direction_xy.to(_GEOMETRY))
    return c.axes[code].to(rotation.dtype), c.order[code]


@functools.cache
def _column_index(n: int) -> Tensor:
    """(N, N + 1) long: row i = [i, the other objects in index order, N (the push row)]."""
    with torch.inference_mode(False):
        rows = [[i, *(j for j in range(n) if j != i), n] for i in range(n)]
        return torch.tensor(rows, dtype=torch.long)


def _as_batch(name: str, value: Tensor | float, shape: tuple[int, ...]) -> Tensor:
    """``value`` as a CPU tensor of ``shape`` (a number or 0-d tensor is repeated when ``shape``
    is one-dimensional), detached, in its own float dtype (float64 for numbers)."""
    t = value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=_GEOMETRY)
    if t.requires_grad:
        t = t.detach()
    if not t.is_cpu:
        t = t.cpu()
    if t.ndim == 0 and len(shape) == 1:
        t = t.expand(shape)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return t


def _push_batch(
    push_start: Tensor, push_direction: Tensor, table_z: Tensor | float, b: int
) -> tuple[Tensor, Tensor]:
    """The pushes of :func:`encode_push`, checked: ``(push (B, 7), d_xy (B, 2))``, float64 on
    the CPU: start (3), direction (3), table height, and the unit horizontal direction."""
    start = _as_batch("push_start", push_start, (b, 3))
    direction = _as_batch("push_direction", push_direction, (b, 3))
    table = _as_batch("table_z", table_z, (b,))
    push = torch.cat((start, direction, table.unsqueeze(1)), dim=1).to(_GEOMETRY)
    horizontal = push[:, 3:5].norm(dim=-1, keepdim=True)
    # One check for both: NaN if any value is not finite (0 · ±inf is NaN), else the smallest
    # horizontal length (a sum that overflows is sorted out below).
    if not float(horizontal.amin() + push.sum() * 0.0) >= 1e-9:
        for name, value in (("push_start", start), ("push_direction", direction)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} must be finite")
        if not bool(torch.isfinite(table).all()):
            raise ValueError("table_z must be finite")
        if bool((horizontal < 1e-9).any()):
            raise ValueError("push_direction must have a horizontal component (got a vertical one)")
    return push, push[:, 3:5] / horizontal


def encode_push(
    scene: SceneBatch,
    push_start: Tensor,
    push_direction: Tensor,
    table_z: Tensor | float,
    adapter: FrameAdapter | None = None,
    dtype: torch.dtype = torch.float32,
) -> DynamicsInputs:
    """Encode B scenes and their pushes for the dynamics network (module docstring, steps 1–3).

    Every ego-relative input is linear in a per-object table (one row per object, one for the
    push; columns at the top of this module) once the ego's centre is subtracted: ego i maps
    each row with one (20 × 15) matrix T_i. T_i copies the confidence, height, sizes and
    exponents, turns the centre offset, the push start offset and the push direction by −ψ_i,
    and multiplies q'_j by the conjugate of the ego's yaw quaternion (0, 0, sin ψ_i/2,
    cos ψ_i/2), which turns q'_j's (x, y) part by −ψ_i/2 and its (z, w) part by +ψ_i/2. The
    yaw comes from q' = q ⊗ q_P: ψ = 2 atan(q'_z / q'_w), the twist of a swing-twist split (the
    processed z-axis points up, so q'_w ≠ 0 unless ψ = π). Each ego's columns are its rows of
    the table in the order [ego, the others, the push], so all of them are one batched product.

    Args:
        scene: B scenes of N object slots, world frame.
        push_start: (B, 3) pusher start point, world frame, metres.
        push_direction: (B, 3) push direction, world frame; only its horizontal part is used
            (normalised), it must not be vertical.
        table_z: (B,) table-top heights in metres (or one number for all scenes).
        adapter: height frame of the network (default: table-relative).
        dtype: float dtype of ``x`` and ``a``.

    Returns:
        The encoded inputs; ``x`` is (B·N, 13, N) and ``a`` (B·N, 5).
    """
    c = _constants()
    b, n = scene.mask.shape
    push, d_xy = _push_batch(push_start, push_direction, table_z, b)
    mask = scene.mask if scene.mask.is_cpu else scene.mask.cpu()
    objects = torch.cat((scene.sizes, scene.exponents, scene.positions, scene.quaternions), -1)
    objects = (objects.detach() if objects.requires_grad else objects).to("cpu", _GEOMETRY)
    # Padded slots may hold anything finite; give them a harmless identity pose.
    quaternion = torch.where(mask.unsqueeze(-1), objects[..., 8:12], c.identity)
    unit = quaternion / quaternion.norm(dim=-1, keepdim=True)  # (B, N, 4)
    rotation_in = _rotation_matrix(unit)

    code = _code(rotation_in, objects[..., 3:5], d_xy)  # (B, N)
    axes = c.axes[code]
    rotation = rotation_in @ axes
    sizes = objects[..., 0:3].gather(-1, c.order[code])
    quaternions = (unit.unsqueeze(-2) @ c.axes_product[code]).view(b, n, 3, 4)
    processed = quaternions[:, :, 0]  # (B, N, 4): the quaternion of R'
    half_yaw = torch.atan(processed[..., 2:3] / processed[..., 3:4])  # (B, N, 1): ψ / 2
    angles = torch.addcmul(c.turn_phases, half_yaw, c.turn_factors)  # (B, N, 5), [1] = ψ
    # T_i, times m_i: a padded ego's rows (and push) come out 0.
    confidence = mask.to(_GEOMETRY)
    coefficients = angles.cos() * confidence.unsqueeze(-1)
    turn = torch.mm(coefficients.view(b * n, 5), c.turn_map)
    turn = turn.view(b, n, _TABLE_COLUMNS, _MAPPED_COLUMNS)

    rows = torch.cat((confidence.unsqueeze(-1), objects, sizes, processed), dim=-1)
    push_row = torch.mm(torch.cat((push[:, :3], d_xy), dim=1), c.push_placement)
    table = torch.cat((rows, push_row.unsqueeze(1)), dim=1)  # (B, N + 1, 20)
    # Subtracted from every row of ego i: its centre (x, y), and table_z − offset from heights.
    level = push[:, 6:7] - adapter.height_offset if adapter is not None else push[:, 6:7]
    origin = torch.addcmul(rows * c.origin_xy, level.view(b, 1, 1), c.height_column)
    columns = table[:, _column_index(n)] - origin.view(b, n, 1, _TABLE_COLUMNS)
    mapped = columns @ turn  # (B, N_i, N + 1, 15)

    features = mapped.narrow(2, 0, n)  # (B, N_i, C, 15), already times m_i
    # Quaternions with w ≥ 0, and the confidence m_i m_j on every row (padded columns are 0).
    sign = torch.where(features[..., 7:8] < 0, c.quaternion_flip, 1.0) * features[..., :1]
    x = torch.empty((b * n, FEATURE_DIM, n), dtype=dtype)
    out = x.view(b, n, FEATURE_DIM, n).transpose(2, 3)
    torch.mul(features[..., :FEATURE_DIM], sign, out=out)  # (B, N_i, C, 13), cast to dtype
    action = mapped[:, :, n].index_select(-1, c.action_columns)

    return DynamicsInputs(
        x=x,
        a=action.reshape(b * n, ACTION_DIM).to(dtype),
        ego_mask=mask.reshape(b * n),
        rotation=rotation,
        position=objects[..., 5:8],
        axes=axes,
        sizes=sizes,
        planar_yaw=angles[..., 1],
        object_mask=mask,
        positions_in=scene.positions,
        quaternions_in=scene.quaternions,
        turn_basis=quaternions[:, :, 1:],
    )


def _delta(inputs: DynamicsInputs, delta: Tensor) -> Tensor:
    b, n = inputs.object_mask.shape
    if tuple(delta.shape) == (b * n, 3):
        delta = delta.reshape(b, n, 3)
    if tuple(delta.shape) != (b, n, 3):
        raise ValueError(
            f"delta must have shape ({b * n}, 3) or ({b}, {n}, 3), got {tuple(delta.shape)}"
        )
    return delta.to("cpu", _GEOMETRY)  # differentiable: poses may enter a loss


def planar_motion_matrix(delta: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation and translation of M(Δx, Δy, Δθ) (spec §1.7).

    Args:
        delta: (..., 3) (Δx, Δy, Δθ), m, m, rad.

    Returns:
        ``(rotation (..., 3, 3), translation (..., 3))``: yaw Δθ and (Δx, Δy, 0).
    """
    translation = torch.cat((delta[..., :2], torch.zeros_like(delta[..., :1])), dim=-1)
    return yaw_matrix(delta[..., 2]), translation


def apply_prediction(inputs: DynamicsInputs, delta: Tensor) -> tuple[Tensor, Tensor]:
    """World poses after the push from the network's (Δx, Δy, Δθ), in the ORIGINAL object axes.

    T'_new = T'_old · M(Δ) in each object's processed body frame, then R_new = R'_new Pᵀ undoes
    the canonical axis permutation (module docstring), so the scene's sizes still apply. As
    quaternions: R_new = R P M Pᵀ, and P M Pᵀ turns by Δθ about the original axis P e_z, so
    q_new = q ⊗ (sin(Δθ/2) P e_z, cos(Δθ/2)).

    Args:
        inputs: the encoding the prediction was made from.
        delta: (B·N, 3) or (B, N, 3) (Δx, Δy, Δθ), m, m, rad.

    Returns:
        ``(positions (B, N, 3) m, quaternions (B, N, 4) xyzw with w ≥ 0)``, world frame, in the
        dtype and on the device of the input scene; padded objects keep their input pose.
    """
    d = _delta(inputs, delta)
    b, n = inputs.object_mask.shape
    p_new = inputs.position + (inputs.rotation[..., :2] @ d[..., :2, None]).view(b, n, 3)
    basis = inputs.turn_basis
    if basis is None:
        unit = matrix_to_quaternion(inputs.rotation @ inputs.axes.transpose(-1, -2))
        z_axis = torch.cat((inputs.axes[..., 2], torch.zeros_like(unit[..., :1])), dim=-1)
        basis = torch.stack((unit, _hamilton(unit, z_axis)), dim=-2)
    # (cos Δθ/2, sin Δθ/2) (B, N, 1, 2)
    half_turn = (0.5 * d[..., 2:] + _constants().sine_phase).cos().unsqueeze(-2)
    q_new = (half_turn @ basis).view(b, n, 4)
    q_new = torch.where(q_new[..., 3:] < 0, -q_new, q_new)
    ref_p, ref_q = inputs.positions_in, inputs.quaternions_in
    keep = inputs.object_mask.to(ref_p.device).unsqueeze(-1)
    positions = torch.where(keep, p_new.to(ref_p.device, ref_p.dtype), ref_p)
    quaternions = torch.where(keep, q_new.to(ref_q.device, ref_q.dtype), ref_q)
    return positions, quaternions


def motion_targets(
    inputs: DynamicsInputs, positions_after: Tensor, quaternions_after: Tensor
) -> Tensor:
    """Training targets (spec §1.7): T_diff = T'_old⁻¹ T'_new → (Δx, Δy, Δθ) per ego.

    The after pose is processed with the same axis permutation P as the before pose, so the
    target is the ego's planar displacement and yaw change in its own processed body frame.

    Args:
        inputs: the encoding of the before-push scene.
        positions_after: (B, N, 3) centres after the push, world frame, m.
        quaternions_after: (B, N, 4) orientations after the push (x, y, z, w), world frame,
            in the same (original) axes as the scene.

    Returns:
        (B·N, 3) targets (m, m, rad), dtype of ``inputs.x``; zero for padded egos.
    """
    b, n = inputs.object_mask.shape
    if tuple(positions_after.shape) != (b, n, 3):
        raise ValueError(
            f"positions_after must have shape {(b, n, 3)}, got {tuple(positions_after.shape)}"
        )
    if tuple(quaternions_after.shape) != (b, n, 4):
        raise ValueError(
            f"quaternions_after must have shape {(b, n, 4)}, got {tuple(quaternions_after.shape)}"
        )
    mask = inputs.object_mask
    q_after = quaternions_after.detach().cpu().to(_GEOMETRY)
    q_after = torch.where(
        mask[..., None], q_after, torch.tensor([0.0, 0.0, 0.0, 1.0]).to(_GEOMETRY)
    )
    r_new = quaternion_to_matrix(q_after) @ inputs.axes
    p_new = positions_after.detach().cpu().to(_GEOMETRY)
    r_old_t = inputs.rotation.transpose(-1, -2)
    r_diff = r_old_t @ r_new
    p_diff = (r_old_t @ (p_new - inputs.position)[..., None])[..., 0]
    target = torch.stack(
        (p_diff[..., 0], p_diff[..., 1], torch.atan2(r_diff[..., 1, 0], r_diff[..., 0, 0])), -1
    )
    target = target * mask[..., None].to(_GEOMETRY)
    return target.reshape(b * n, 3).to(dtype=inputs.x.dtype, device=inputs.x.device)


def motion_loss(
    prediction: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    orientation_weight: float = ORIENTATION_WEIGHT,
) -> Tensor:
    """Dynamics loss (thesis eq. 2.5.9, spec §1.9), mean over the real egos:

    ‖Δp − Δp̂‖² + w · (1 − cos(Δθ − Δθ̂))², with w = 0.1 (the cosine term squared).

    Args:
        prediction: (E, 3) predicted (Δx, Δy, Δθ), m, m, rad.
        target: (E, 3) targets, same units.
        mask: (E,) bool, the egos to count (default: all).
        orientation_weight: w.

    Returns:
        Scalar loss (m² units for the position term).
    """
    if prediction.ndim != 2 or prediction.shape[1] != 3:
        raise ValueError(f"prediction must have shape (E, 3), got {tuple(prediction.shape)}")
    if target.shape != prediction.shape:
        raise ValueError(
            f"target must have shape {tuple(prediction.shape)}, got {tuple(target.shape)}"
        )
    position = (prediction[:, :2] - target[:, :2]).square().sum(-1)
    orientation = (1.0 - torch.cos(prediction[:, 2] - target[:, 2])).square()
    per_ego = position + orientation_weight * orientation
    if mask is None:
        return per_ego.mean()
    if mask.shape != prediction.shape[:1] or mask.dtype != torch.bool:
        raise ValueError(
            f"mask must be a bool tensor of shape ({prediction.shape[0]},), "
            f"got {tuple(mask.shape)} {mask.dtype}"
        )
    count = mask.sum()
    if int(count) == 0:
        raise ValueError("mask selects no ego")
    return (per_ego * mask.to(per_ego.dtype)).sum() / count.to(per_ego.dtype)
