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
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from sqpd.models.poses import matrix_to_quaternion, planar_split, quaternion_to_matrix, yaw_matrix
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
        planar_yaw: (B, N) yaw ψ of each object's planar frame C, rad (float64, CPU).
        object_mask: (B, N) bool (CPU).
        positions_in: (B, N, 3) the input positions (for padded objects), scene dtype/device.
        quaternions_in: (B, N, 4) the input quaternions, scene dtype/device.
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

    def to(self, device: torch.device | str) -> DynamicsInputs:
        """The same inputs with ``x``, ``a`` and ``ego_mask`` on ``device``."""
        return replace(
            self, x=self.x.to(device), a=self.a.to(device), ego_mask=self.ego_mask.to(device)
        )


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
    b, n = rotation.shape[:2]
    up = rotation[..., 2, :]  # (B, N, 3): world-z component of each object axis
    symmetric = (exponents[..., 0] - exponents[..., 1]).abs() < SYMMETRIC_EXPONENT_TOLERANCE
    k_z = torch.where(
        symmetric, up.abs().argmax(-1), torch.full_like(symmetric, 2, dtype=torch.long)
    )
    sign_z = torch.where(up.gather(-1, k_z[..., None])[..., 0] < 0, -1.0, 1.0).to(rotation.dtype)
    d = torch.cat((direction_xy, torch.zeros_like(direction_xy[:, :1])), dim=-1)
    along = torch.einsum("bnik,bi->bnk", rotation, d)  # (B, N, 3): r_k · d
    candidates = along.abs().scatter(-1, k_z[..., None], -1.0)
    k_x = candidates.argmax(-1)
    sign_x = torch.where(along.gather(-1, k_x[..., None])[..., 0] < 0, -1.0, 1.0).to(rotation.dtype)
    k_y = 3 - k_x - k_z
    eye = torch.eye(3, dtype=rotation.dtype)
    col_x = eye[k_x] * sign_x[..., None]
    col_z = eye[k_z] * sign_z[..., None]
    col_y = torch.linalg.cross(col_z, col_x)
    axes = torch.stack((col_x, col_y, col_z), dim=-1)
    order = torch.stack((k_x, k_y, k_z), dim=-1)
    return axes.reshape(b, n, 3, 3), order


def _ego_order(n: int) -> Tensor:
    """(N, N) long: row i = [i, then the other objects in index order]."""
    rows = [[i, *(j for j in range(n) if j != i)] for i in range(n)]
    return torch.tensor(rows, dtype=torch.long)


def _as_batch(name: str, value: Tensor | float, shape: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(value, dtype=_GEOMETRY).detach().cpu()
    if t.ndim == 0 and len(shape) == 1:
        t = t.expand(shape)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite")
    return t


def encode_push(
    scene: SceneBatch,
    push_start: Tensor,
    push_direction: Tensor,
    table_z: Tensor | float,
    adapter: FrameAdapter | None = None,
    dtype: torch.dtype = torch.float32,
) -> DynamicsInputs:
    """Encode B scenes and their pushes for the dynamics network (module docstring, steps 1–3).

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
    adapter = adapter if adapter is not None else FrameAdapter()
    b, n = scene.mask.shape
    start = _as_batch("push_start", push_start, (b, 3))
    direction = _as_batch("push_direction", push_direction, (b, 3))
    table = _as_batch("table_z", table_z, (b,))
    horizontal = direction[:, :2].norm(dim=-1, keepdim=True)
    if bool((horizontal < 1e-9).any()):
        raise ValueError("push_direction must have a horizontal component (got a vertical one)")
    d_xy = direction[:, :2] / horizontal
    mask = scene.mask.detach().cpu()
    sizes = scene.sizes.detach().cpu().to(_GEOMETRY)
    exponents = scene.exponents.detach().cpu().to(_GEOMETRY)
    position = scene.positions.detach().cpu().to(_GEOMETRY)
    quaternion = scene.quaternions.detach().cpu().to(_GEOMETRY)
    # Padded slots may hold anything finite; give them a harmless identity pose.
    quaternion = torch.where(
        mask[..., None], quaternion, torch.tensor([0.0, 0.0, 0.0, 1.0]).to(_GEOMETRY)
    )
    rotation_in = quaternion_to_matrix(quaternion)

    axes, order = canonical_axes(rotation_in, exponents, d_xy)
    rotation = rotation_in @ axes
    sizes_p = sizes.gather(-1, order)
    yaw, c_xy, _, _ = planar_split(rotation, position)
    c_rot_t = yaw_matrix(yaw).transpose(-1, -2)  # (B, N, 3, 3): C_i rotation transposed

    # Object j seen from ego i: (B, N_i, N_j, ...)
    offset = (
        position[:, None, :, :]
        - torch.cat((c_xy, torch.zeros_like(c_xy[..., :1])), dim=-1)[:, :, None, :]
    )
    rel_pos = torch.einsum("bikl,bijl->bijk", c_rot_t, offset)
    height = position[..., 2] - table[:, None] + adapter.height_offset  # (B, N)
    rel_pos[..., 2] = height[:, None, :].expand(b, n, n)
    rel_quat = matrix_to_quaternion(c_rot_t[:, :, None] @ rotation[:, None, :])
    shape = torch.cat((sizes_p, exponents), dim=-1)[:, None, :, :].expand(b, n, n, 5)
    conf = (mask[:, None, :] & mask[:, :, None]).to(_GEOMETRY)[..., None]
    features = torch.cat((conf, rel_pos, rel_quat, shape), dim=-1) * conf  # (B, Ni, Nj, 13)
    idx = _ego_order(n)  # (Ni, C)
    features = features.gather(2, idx[None, :, :, None].expand(b, n, n, FEATURE_DIM))
    x = features.permute(0, 1, 3, 2).reshape(b * n, FEATURE_DIM, n)

    s_offset = start[:, None, :2] - c_xy  # (B, N, 2)
    s_rel = torch.einsum("bikl,bil->bik", c_rot_t[..., :2, :2], s_offset)
    s_height = (start[:, 2] - table + adapter.height_offset)[:, None].expand(b, n)
    angle = torch.atan2(d_xy[:, 1], d_xy[:, 0])[:, None] - yaw
    action = torch.stack((s_rel[..., 0], s_rel[..., 1], s_height, angle.cos(), angle.sin()), -1)
    action = action * mask[..., None].to(_GEOMETRY)

    return DynamicsInputs(
        x=x.to(dtype),
        a=action.reshape(b * n, ACTION_DIM).to(dtype),
        ego_mask=mask.reshape(b * n),
        rotation=rotation,
        position=position,
        axes=axes,
        sizes=sizes_p,
        planar_yaw=yaw,
        object_mask=mask,
        positions_in=scene.positions,
        quaternions_in=scene.quaternions,
    )


def _delta(inputs: DynamicsInputs, delta: Tensor) -> Tensor:
    b, n = inputs.object_mask.shape
    if tuple(delta.shape) == (b * n, 3):
        delta = delta.reshape(b, n, 3)
    if tuple(delta.shape) != (b, n, 3):
        raise ValueError(
            f"delta must have shape ({b * n}, 3) or ({b}, {n}, 3), got {tuple(delta.shape)}"
        )
    return delta.cpu().to(_GEOMETRY)  # differentiable: poses may enter a loss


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
    the canonical axis permutation (module docstring), so the scene's sizes still apply.

    Args:
        inputs: the encoding the prediction was made from.
        delta: (B·N, 3) or (B, N, 3) (Δx, Δy, Δθ), m, m, rad.

    Returns:
        ``(positions (B, N, 3) m, quaternions (B, N, 4) xyzw with w ≥ 0)``, world frame, in the
        dtype and on the device of the input scene; padded objects keep their input pose.
    """
    d = _delta(inputs, delta)
    m_rot, m_trans = planar_motion_matrix(d)
    r_new = inputs.rotation @ m_rot
    p_new = inputs.position + (inputs.rotation @ m_trans[..., None])[..., 0]
    r_orig = r_new @ inputs.axes.transpose(-1, -2)
    q_new = matrix_to_quaternion(r_orig)
    ref_p, ref_q = inputs.positions_in, inputs.quaternions_in
    keep = inputs.object_mask.to(ref_p.device)[..., None]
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
