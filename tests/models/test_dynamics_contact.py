"""Contact features of the dynamics network: known gaps, reaches and clearances, padding, and
an SE(2)-equivariant network that reads them and survives its checkpoint."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torch import Tensor

from sqpd.models.checkpoints import load_dynamics, save_dynamics
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_contact import NO_REACH, PUSHER_RADIUS, contact_features
from sqpd.models.nets.dynamics_encoding import encode_push
from sqpd.models.poses import matrix_to_quaternion, quaternion_to_matrix, yaw_matrix
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.training.dynamics import with_position_noise

F64 = torch.float64
BOX, CYLINDER = (0.2, 0.2), (0.2, 1.0)


Upright = tuple[tuple[float, float, float], tuple[float, float], float, float, float]


def _scene(objects: list[Upright], slots: int | None = None) -> SceneBatch:
    """One scene of upright objects: (half sizes, exponents, x, y, yaw), padded to ``slots``."""
    n = len(objects)
    slots = slots or n
    sizes = torch.full((1, slots, 3), 0.02, dtype=F64)
    exps = torch.full((1, slots, 2), 0.2, dtype=F64)
    pos = torch.zeros(1, slots, 3, dtype=F64)
    quat = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).repeat(1, slots, 1)
    for i, (a, e, x, y, yaw) in enumerate(objects):
        sizes[0, i] = torch.tensor(a, dtype=F64)
        exps[0, i] = torch.tensor(e, dtype=F64)
        pos[0, i] = torch.tensor([x, y, a[2]], dtype=F64)
        quat[0, i] = torch.tensor([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)], dtype=F64)
    mask = torch.arange(slots) < n
    return SceneBatch(sizes, exps, pos, quat, mask[None])


def _features(scene: SceneBatch, start: tuple[float, float], angle: float = 0.0) -> Tensor:
    push = torch.tensor([[start[0], start[1], 0.02]], dtype=F64)
    d = torch.tensor([[math.cos(angle), math.sin(angle), 0.0]], dtype=F64)
    inputs = encode_push(scene, push, d, 0.0, dtype=F64)
    n = scene.mask.shape[1]
    return contact_features(inputs.x, inputs.a).view(n, n, -1)


def test_gap_direction_and_contact_point_of_a_box_and_a_cylinder() -> None:
    # A 10 cm box at the origin and a cylinder of radius 3 cm centred 12 cm away: gap 4 cm.
    scene = _scene([((0.05, 0.05, 0.05), BOX, 0.0, 0.0, 0.0),
                    ((0.03, 0.03, 0.03), CYLINDER, 0.12, 0.0, 0.0)])  # fmt: skip
    f = _features(scene, (-0.1, 0.0))
    ego_box = f[0]
    assert float(ego_box[0, 0]) == 0.0  # no gap to itself
    torch.testing.assert_close(ego_box[1, 0], torch.tensor(0.04, dtype=F64), atol=1e-6, rtol=0)
    torch.testing.assert_close(
        ego_box[1, 1:3], torch.tensor([1.0, 0.0], dtype=F64), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        ego_box[1, 3:5], torch.tensor([0.05, 0.0], dtype=F64), atol=1e-6, rtol=0
    )
    # Seen from the cylinder (the push defines its x axis: +x), the box lies behind it.
    torch.testing.assert_close(f[1][1, 0], torch.tensor(0.04, dtype=F64), atol=1e-6, rtol=0)
    torch.testing.assert_close(
        f[1][1, 1:3], torch.tensor([-1.0, 0.0], dtype=F64), atol=1e-6, rtol=0
    )


def test_a_turned_box_is_measured_on_its_turned_outline() -> None:
    # A 10 cm box turned by 45° has its corner 7.07 cm from its centre along x.
    scene = _scene([((0.05, 0.05, 0.05), BOX, 0.0, 0.0, math.pi / 4),
                    ((0.03, 0.03, 0.03), CYLINDER, 0.15, 0.0, 0.0)])  # fmt: skip
    gap = float(_features(scene, (-0.1, 0.3), angle=0.0)[1][1, 0])
    # e = 0.2 rounds the corner a little: the gap lies a few mm above the sharp corner's 4.93 cm.
    assert 0.0493 <= gap <= 0.056


def test_reach_and_clearance_of_the_push_line() -> None:
    scene = _scene([((0.05, 0.05, 0.05), BOX, 0.0, 0.0, 0.0),
                    ((0.03, 0.03, 0.03), CYLINDER, 0.12, 0.0, 0.0),
                    ((0.02, 0.02, 0.02), BOX, 0.0, 0.08, 0.0)])  # fmt: skip
    f = _features(scene, (-0.1, 0.0))[0]  # ego: the pushed box, push along +x through centres
    reach, clearance = f[:, 5], f[:, 6]
    torch.testing.assert_close(
        reach[0], torch.tensor(0.05 - PUSHER_RADIUS, dtype=F64), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        reach[1], torch.tensor(0.19 - PUSHER_RADIUS, dtype=F64), atol=1e-6, rtol=0
    )
    assert float(reach[2]) == NO_REACH  # the third box is 8 cm to the side
    torch.testing.assert_close(
        clearance[0], torch.tensor(-0.05 - PUSHER_RADIUS, dtype=F64), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        clearance[2], torch.tensor(0.06 - PUSHER_RADIUS, dtype=F64), atol=1e-3, rtol=0
    )


def test_padded_columns_are_zero_and_finite() -> None:
    scene = _scene([((0.05, 0.05, 0.05), BOX, 0.0, 0.0, 0.0),
                    ((0.03, 0.03, 0.03), CYLINDER, 0.12, 0.0, 0.0)], slots=4)  # fmt: skip
    f = _features(scene, (-0.1, 0.0))
    assert bool(torch.isfinite(f).all())
    assert float(f[:, 2:].abs().max()) == 0.0  # columns of padded objects
    assert float(f[2:].abs().max()) == 0.0  # rows of padded egos


def _scenes(seed: int) -> tuple[SceneBatch, Tensor, Tensor]:
    scene = random_scenes(
        6, SceneSpec(min_objects=2, max_objects=4, penetration=None), seed=seed, dtype=F64
    )
    centre = scene.positions[:, 0]
    angles = torch.linspace(-3.0, 3.0, 6, dtype=F64)
    d = torch.stack((angles.cos(), angles.sin(), torch.zeros_like(angles)), -1)
    return scene, centre - 0.1 * d, d


def test_a_network_with_contact_features_is_se2_equivariant_and_round_trips(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = DynamicsModel(
        DynamicsNetwork(DynamicsConfig(length_scale=10.0, contact_features=True))
    ).eval()
    scene, start, direction = _scenes(seed=4)
    alpha, shift = 1.1, torch.tensor([0.2, -0.07, 0.0], dtype=F64)
    rz = yaw_matrix(torch.tensor(alpha, dtype=F64))
    turned_q = matrix_to_quaternion(rz @ quaternion_to_matrix(scene.quaternions))
    moved = scene.with_poses(scene.positions @ rz.T + shift, turned_q)
    table = torch.zeros(6, dtype=F64)
    with torch.no_grad():
        base = model(scene, start, direction, table)
        turned = model(moved, start @ rz.T + shift, direction @ rz.T, table)
    m = scene.mask
    assert float(base.delta[m].abs().max()) > 1e-4
    torch.testing.assert_close(turned.delta[m], base.delta[m], atol=1e-4, rtol=0.0)
    save_dynamics(tmp_path / "dyn", model, data_seed=0, data_hash="x", command="test")
    loaded = load_dynamics(tmp_path / "dyn")
    assert loaded.network.config.contact_features
    with torch.no_grad():
        again = loaded(scene, start, direction, table)
    assert torch.equal(again.delta, base.delta)
    # The features given beforehand (as training does) are the ones the forward computes with
    # autograd on (torch's); without it (inference) the compiled ones, equal up to rounding.
    inputs = model.encode(scene, start, direction, table)
    given = model.network(inputs.x, inputs.a, contact_features(inputs.x, inputs.a))
    computed = model.network(inputs.x, inputs.a)
    assert torch.equal(given, computed)
    with torch.no_grad():
        inference = model.network(inputs.x, inputs.a)
    torch.testing.assert_close(inference, computed.detach(), atol=1e-6, rtol=0.0)  # float32


def test_position_noise_moves_only_the_other_real_objects() -> None:
    scene, start, direction = _scenes(seed=1)
    inputs = encode_push(scene, start, direction, 0.0)
    noisy = with_position_noise(inputs.x, 0.01, torch.Generator().manual_seed(0))
    changed = (noisy != inputs.x).any(1)  # (E, M)
    real = inputs.x[:, 0] > 0
    assert not bool(changed[:, 0].any())  # the ego stays at its origin
    assert not bool((changed & ~real).any())  # padding stays zero
    assert bool(changed[:, 1:][real[:, 1:]].all())
    assert torch.equal(noisy[:, 3:], inputs.x[:, 3:])  # only x and y


@pytest.mark.parametrize("contact", [False, True])
def test_config_round_trips_through_its_dict(contact: bool) -> None:
    config = DynamicsConfig(length_scale=10.0, contact_features=contact)
    assert DynamicsConfig.from_dict(config.to_dict()) == config
    assert DynamicsNetwork(config).ego.layers[0].in_features == 13 + 7 * contact
