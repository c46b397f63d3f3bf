"""Pose helpers against scipy, and the planar split T = C·U."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sqpd.models.poses import (
    inverse_transform_points,
    matrix_to_quaternion,
    planar_split,
    quaternion_to_matrix,
    transform_points,
    wrap_angle,
    yaw_from_quaternion,
    yaw_matrix,
)

F64 = torch.float64


@pytest.fixture
def rotations() -> Rotation:
    return Rotation.random(200, random_state=0)


def test_quaternions_are_scalar_last_like_scipy(rotations: Rotation) -> None:
    q = torch.tensor(rotations.as_quat(), dtype=F64)  # scipy: (x, y, z, w)
    assert torch.allclose(quaternion_to_matrix(q), torch.tensor(rotations.as_matrix()), atol=1e-12)
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    assert torch.allclose(back, q * torch.sign(q[:, 3:]), atol=1e-12)
    # Half-turns, where naive trace-based conversion breaks down.
    half_turns = torch.tensor(Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix())
    assert torch.allclose(
        quaternion_to_matrix(matrix_to_quaternion(half_turns)), half_turns, atol=1e-12
    )


def test_yaw_and_wrap() -> None:
    yaw = torch.linspace(-3.0, 3.0, 13, dtype=F64)
    q = torch.stack(
        (torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2), torch.cos(yaw / 2)), -1
    )
    assert torch.allclose(yaw_from_quaternion(q), yaw, atol=1e-12)
    assert torch.allclose(yaw_matrix(yaw), quaternion_to_matrix(q), atol=1e-12)
    assert torch.allclose(wrap_angle(yaw + 4 * torch.pi), yaw, atol=1e-12)


def test_planar_split_recomposes_and_c_is_a_pure_yaw(rotations: Rotation) -> None:
    r = torch.tensor(rotations.as_matrix())
    p = torch.randn(200, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    yaw, xy, u_rot, u_pos = planar_split(r, p)
    c = yaw_matrix(yaw)
    assert torch.allclose(c @ u_rot, r, atol=1e-12)
    assert torch.allclose(xy, p[:, :2])
    assert torch.allclose(u_pos[:, :2], torch.zeros(200, 2, dtype=F64))
    assert torch.allclose(u_pos[:, 2], p[:, 2])
    # U holds no yaw: it is the smallest rotation tilting e_z onto the object's z-axis, so its
    # rotation axis is horizontal (U's z-component of the rotation vector is zero).
    rotvec = Rotation.from_matrix(u_rot.numpy()).as_rotvec()
    assert np.abs(rotvec[:, 2]).max() < 1e-9
    # Upright objects: U is the identity.
    upright = yaw_matrix(yaw)
    _, _, u_up, _ = planar_split(upright, p)
    assert torch.allclose(u_up, torch.eye(3, dtype=F64).expand(200, 3, 3), atol=1e-12)


def test_transform_round_trip() -> None:
    gen = torch.Generator().manual_seed(1)
    r = quaternion_to_matrix(torch.randn(5, 4, dtype=F64, generator=gen))
    p = torch.randn(5, 3, dtype=F64, generator=gen)
    x = torch.randn(5, 7, 3, dtype=F64, generator=gen)
    assert torch.allclose(inverse_transform_points(r, p, transform_points(r, p, x)), x, atol=1e-12)


def test_shape_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="quaternion"):
        quaternion_to_matrix(torch.zeros(3))
    with pytest.raises(ValueError, match="matrix"):
        matrix_to_quaternion(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="position"):
        planar_split(torch.eye(3), torch.zeros(2))
