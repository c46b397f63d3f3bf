"""Pose helpers: quaternions (x, y, z, w) ↔ rotation matrices, yaw, and the planar split T = C·U.

Conventions: quaternions are scalar-last (x, y, z, w), as in ROS and scipy; rotation matrices act
on column vectors; positions are metres; angles radians. A pose maps object-frame points to the
world frame: ``x_world = R @ x_object + p``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_last(name: str, value: Tensor, shape: tuple[int, ...]) -> None:
    if tuple(value.shape[-len(shape) :]) != shape:
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, shape))}), got {tuple(value.shape)}"
        )


def quaternion_to_matrix(quaternion: Tensor) -> Tensor:
    """Rotation matrices of quaternions (x, y, z, w); the quaternion is normalised first.

    Args:
        quaternion: (..., 4) quaternions, scalar last.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    _check_last("quaternion", quaternion, (4,))
    q = quaternion / quaternion.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(matrix: Tensor) -> Tensor:
    """Quaternions (x, y, z, w) of rotation matrices, with ``w ≥ 0``.

    Uses the branch with the largest diagonal term (Shepperd's method), so it is accurate for
    every rotation, including half-turns.

    Args:
        matrix: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) unit quaternions, scalar last.
    """
    _check_last("matrix", matrix, (3, 3))
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate solutions, one per branch; pick the numerically best one per matrix.
    candidates = torch.stack(
        (
            torch.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                         m[..., 1, 0] - m[..., 0, 1], 1 + trace), -1),
            torch.stack((1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                         m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]), -1),
            torch.stack((m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                         m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]), -1),
            torch.stack((m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                         1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]), -1),
        ),
        dim=-2,
    )  # fmt: skip
    scores = torch.stack((trace, m00, m11, m22), dim=-1)
    best = scores.argmax(dim=-1, keepdim=True).unsqueeze(-1).expand(*scores.shape, 4)[..., :1, :]
    q = candidates.gather(-2, best).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)


def yaw_matrix(yaw: Tensor) -> Tensor:
    """Rotations about world z by ``yaw`` radians.

    Args:
        yaw: (...) angles, radians.

    Returns:
        (..., 3, 3) rotation matrices.
    """
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    rows = (c, -s, zero, s, c, zero, zero, zero, one)
    return torch.stack(rows, dim=-1).reshape(*yaw.shape, 3, 3)


def yaw_from_matrix(matrix: Tensor) -> Tensor:
    """Yaw of rotation matrices (radians, in (−π, π]): the heading of the rotated x-axis.

    For an object tilted away from upright this is the yaw of the planar part C of T = C·U
    only when the tilt is small; use :func:`planar_split` for the exact SE(2) part.

    Args:
        matrix: (..., 3, 3) rotation matrices.

    Returns:
        (...) yaw angles.
    """
    _check_last("matrix", matrix, (3, 3))
    return torch.atan2(matrix[..., 1, 0], matrix[..., 0, 0])


def yaw_from_quaternion(quaternion: Tensor) -> Tensor:
    """Yaw (radians) of quaternions (x, y, z, w); see :func:`yaw_from_matrix`.

    Args:
        quaternion: (..., 4) quaternions, scalar last.

    Returns:
        (...) yaw angles in (−π, π].
    """
    return yaw_from_matrix(quaternion_to_matrix(quaternion))


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles to [−π, π)."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def planar_split(rotation: Tensor, position: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Split poses T = (R, p) into a planar part C ∈ SE(2) and a residual U = C⁻¹T (§2.5.1).

    C is the yaw and xy translation of T: its rotation is the smallest rotation that brings the
    object's z-axis onto world z, applied after R, so it is a pure rotation about z; its
    translation is ``(p_x, p_y, 0)``. U keeps the tilt and the height ``p_z``. For an upright
    object U is ``(I, (0, 0, p_z))``. An object upside down (z-axis pointing down) is taken
    about the x-axis back up, so its C is still a pure yaw.

    Args:
        rotation: (..., 3, 3) rotation matrices R.
        position: (..., 3) positions p, metres.

    Returns:
        ``(C_yaw, C_xy, U_rotation, U_position)``: (...) yaw of C in radians, (..., 2) xy
        translation of C in metres, (..., 3, 3) rotation of U and (..., 3) translation of U.
    """
    _check_last("rotation", rotation, (3, 3))
    _check_last("position", position, (3,))
    z_axis = rotation[..., :, 2]
    # Rodrigues rotation taking z_axis onto e_z; near-antiparallel, flip about x first.
    flipped = z_axis[..., 2] < -0.999999
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=rotation.dtype))
    r = torch.where(flipped[..., None, None], flip @ rotation, rotation)
    z = r[..., :, 2]
    axis = torch.stack((z[..., 1], -z[..., 0], torch.zeros_like(z[..., 0])), dim=-1)  # z × e_z
    cos_t = z[..., 2].clamp(-1.0, 1.0)
    skew = torch.zeros(*axis.shape[:-1], 3, 3, dtype=rotation.dtype)
    skew[..., 0, 2], skew[..., 1, 2] = axis[..., 1], -axis[..., 0]
    skew[..., 2, 0], skew[..., 2, 1] = -axis[..., 1], axis[..., 0]
    eye = torch.eye(3, dtype=rotation.dtype).expand_as(skew)
    # exp of the rotation with |axis| = sin t: I + K + K² / (1 + cos t)
    align = eye + skew + skew @ skew / (1.0 + cos_t)[..., None, None]
    c_rot = align @ r
    yaw = torch.atan2(c_rot[..., 1, 0], c_rot[..., 0, 0])
    c_matrix = yaw_matrix(yaw)
    u_rotation = c_matrix.transpose(-1, -2) @ rotation
    u_position = torch.zeros_like(position)
    u_position[..., 2] = position[..., 2]
    return yaw, position[..., :2], u_rotation, u_position


def transform_points(rotation: Tensor, position: Tensor, points: Tensor) -> Tensor:
    """Map points from an object frame to the world: ``R x + p``.

    Args:
        rotation: (..., 3, 3); position: (..., 3); points: (..., K, 3), broadcastable.

    Returns:
        (..., K, 3) world points.
    """
    return points @ rotation.transpose(-1, -2) + position.unsqueeze(-2)


def inverse_transform_points(rotation: Tensor, position: Tensor, points: Tensor) -> Tensor:
    """Map world points into an object frame: ``Rᵀ (x − p)``. Shapes as :func:`transform_points`."""
    return (points - position.unsqueeze(-2)) @ rotation


def clip_norm(step: Tensor, limit: float | None) -> Tensor:
    """``step`` (..., k) scaled so that its norm is at most ``limit`` (unchanged when None)."""
    if limit is None:
        return step
    norm = step.norm(dim=-1, keepdim=True)
    clipped: Tensor = step * (limit / norm.clamp_min(limit))
    return clipped


def yaw_quaternion_product(yaw: Tensor, q: Tensor) -> Tensor:
    """q_z(yaw) ⊗ q for (...) yaw (radians) and (..., 4) quaternions (x, y, z, w): the rotation
    about world z applied after q."""
    half = 0.5 * yaw
    c, s = torch.cos(half), torch.sin(half)
    x, y, z, w = q.unbind(-1)
    # Hamilton product with (0, 0, s, c).
    return torch.stack((c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z), dim=-1)
