"""Dynamics network, its encoding, checkpoints and the official-checkpoint import."""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from sqpd.models.checkpoints import (
    checkpoint_paths,
    load_checkpoint,
    load_dynamics,
    read_sidecar,
    save_checkpoint,
    save_dynamics,
)
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import (
    FrameAdapter,
    apply_prediction,
    canonical_axes,
    encode_push,
    motion_loss,
    motion_targets,
    planar_motion_matrix,
)
from sqpd.models.poses import (
    matrix_to_quaternion,
    planar_split,
    quaternion_to_matrix,
    yaw_matrix,
)
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import BUNDLED_WEIGHTS, REPO_ROOT

F64 = torch.float64
OFFICIAL_TABLE_Z = 0.243


# --------------------------------------------------------------------------- helpers


def _official_dir() -> Path | None:
    env = os.environ.get("SQPD_OFFICIAL_DIR")
    root = Path(env) if env else REPO_ROOT.parent / "shared" / "reference" / "official-sqpdnet"
    needed = ("motion_2d_model_best.pkl", "motion_2d_reference_io.json")
    return root if all((root / f).is_file() for f in needed) else None


def _push_at_first_object(
    scene: SceneBatch, angles: Tensor, table_z: float
) -> tuple[Tensor, Tensor]:
    """(start (B, 3), direction (B, 3)): a push aimed through object 0's centre, 8 cm back."""
    d = torch.stack((angles.cos(), angles.sin(), torch.zeros_like(angles)), dim=-1).to(scene.dtype)
    start = scene.positions[:, 0] - 0.08 * d
    start[:, 2] = table_z + 0.01
    return start, d


def _scenes(seed: int, table_z: float = 0.1, count: int = 6) -> tuple[SceneBatch, Tensor, Tensor]:
    spec = SceneSpec(min_objects=2, max_objects=4, penetration=None, table_z=table_z)
    scene = random_scenes(count, spec, seed=seed, dtype=F64)
    angles = torch.linspace(-3.0, 3.0, count, dtype=F64)
    start, d = _push_at_first_object(scene, angles, table_z)
    return scene, start, d


def _random_model(seed: int = 0) -> DynamicsModel:
    torch.manual_seed(seed)
    return DynamicsModel(DynamicsNetwork()).eval()


def _rotation_close(q1: Tensor, q2: Tensor, atol: float) -> None:
    torch.testing.assert_close(
        quaternion_to_matrix(q1), quaternion_to_matrix(q2), atol=atol, rtol=0.0
    )


# --------------------------------------------------------------------------- official reference


def _reference_scene(ref: dict[str, Any], pad: int = 0) -> tuple[SceneBatch, Tensor, Tensor]:
    world = ref["scene_world"]
    sizes, exps = [], []
    for obj in world["object_info"]:
        s = obj["size"]
        if obj["type"] == "box":
            sizes.append([s[0] / 2, s[1] / 2, s[2] / 2])
            exps.append([0.2, 0.2])
        else:  # cylinder, size [r, r, h]
            sizes.append([s[0], s[1], s[2] / 2])
            exps.append([0.2, 1.0])
    positions = list(world["positions_old"])
    quats = list(world["orientations_old_xyzw"])
    mask = [True] * len(sizes)
    for _ in range(pad):  # finite junk in padded slots
        sizes.append([0.05, 0.02, 0.03])
        exps.append([0.3, 0.7])
        positions.append([0.41, 0.01, 0.5])
        quats.append([0.1, 0.2, 0.3, 0.9])
        mask.append(False)

    def t(v: list[list[float]]) -> Tensor:
        return torch.tensor(v, dtype=F64)[None]

    scene = SceneBatch(t(sizes), t(exps), t(positions), t(quats), torch.tensor([mask]))
    phi, xs, ys, zs = world["action_coord"]["value"]
    start = torch.tensor([[xs, ys, zs]], dtype=F64)
    direction = torch.tensor([[math.cos(phi), math.sin(phi), 0.0]], dtype=F64)
    return scene, start, direction


@pytest.fixture(scope="module")
def official(tmp_path_factory: pytest.TempPathFactory) -> tuple[DynamicsModel, dict[str, Any]]:
    root = _official_dir()
    if root is None:
        pytest.skip("official SQPD-Net reference (../shared/reference/official-sqpdnet) absent")
    from sqpd.models.official_import import import_official

    out = tmp_path_factory.mktemp("official")
    import_official(root / "motion_2d_model_best.pkl", out)
    model = load_dynamics(out / "dynamics")
    ref = json.loads((root / "motion_2d_reference_io.json").read_text())
    return model, ref


@pytest.mark.official
def test_official_encoding_matches_reference(
    official: tuple[DynamicsModel, dict[str, Any]],
) -> None:
    model, ref = official
    assert model.adapter == FrameAdapter(height_offset=OFFICIAL_TABLE_Z)
    x_ref = torch.tensor(ref["network_input"]["x_padded"]["value"])  # (3, 13, 4)
    a_ref = torch.tensor(ref["network_input"]["a"]["value"])
    # Padded to 4 slots like the official loader; slot 3 is a padded object.
    scene, start, direction = _reference_scene(ref, pad=1)
    inputs = model.encode(scene, start, direction, torch.tensor([OFFICIAL_TABLE_Z]))
    assert inputs.x.shape == (4, 13, 4)
    torch.testing.assert_close(inputs.x[:3], x_ref, atol=1e-6, rtol=0.0)
    torch.testing.assert_close(inputs.a[:3], a_ref, atol=1e-6, rtol=0.0)
    assert inputs.ego_mask.tolist() == [True, True, True, False]
    assert not inputs.x[3].any()
    assert not inputs.a[3].any()
    t_old = torch.tensor(ref["processed_world_poses_T_old"], dtype=F64)
    torch.testing.assert_close(inputs.rotation[0, :3], t_old[:, :3, :3], atol=1e-8, rtol=0.0)
    params = torch.tensor(ref["processed_dsq_params_first5"]["value"], dtype=F64).T
    torch.testing.assert_close(inputs.sizes[0, :3], params[:, :3], atol=1e-12, rtol=0.0)
    # Unpadded (3 slots) gives the first 3 columns.
    scene3, _, _ = _reference_scene(ref)
    inputs3 = model.encode(scene3, start, direction, torch.tensor([OFFICIAL_TABLE_Z]))
    torch.testing.assert_close(inputs3.x, x_ref[:, :, :3], atol=1e-6, rtol=0.0)


@pytest.mark.official
def test_official_network_output_matches_reference(
    official: tuple[DynamicsModel, dict[str, Any]],
) -> None:
    model, ref = official
    out_ref = torch.tensor(ref["network_output"]["value"])
    x_ref = torch.tensor(ref["network_input"]["x_padded"]["value"])
    a_ref = torch.tensor(ref["network_input"]["a"]["value"])
    scene, start, direction = _reference_scene(ref, pad=1)
    with torch.no_grad():
        on_reference_inputs = model.network(x_ref, a_ref)
        prediction = model(scene, start, direction, torch.tensor([OFFICIAL_TABLE_Z]))
    torch.testing.assert_close(on_reference_inputs, out_ref, atol=1e-5, rtol=0.0)
    torch.testing.assert_close(prediction.delta[0, :3].float(), out_ref, atol=1e-5, rtol=0.0)
    assert not prediction.delta[0, 3].any()


@pytest.mark.official
def test_official_predicted_world_poses_match_reference(
    official: tuple[DynamicsModel, dict[str, Any]],
) -> None:
    model, ref = official
    scene, start, direction = _reference_scene(ref, pad=1)
    with torch.no_grad():
        prediction = model(scene, start, direction, torch.tensor([OFFICIAL_TABLE_Z]))
    t_new = torch.tensor(ref["predicted_world_poses_T_new"]["value"], dtype=F64)  # processed axes
    t_old = torch.tensor(ref["processed_world_poses_T_old"], dtype=F64)
    torch.testing.assert_close(prediction.positions[0, :3], t_new[:, :3, 3], atol=1e-5, rtol=0.0)
    positions, _ = model.predict(scene, start, direction, torch.tensor([OFFICIAL_TABLE_Z]))
    assert torch.equal(positions, prediction.positions)
    model.warm_up()
    # The reference is in processed axes; map it back to the original axes independently:
    # P = R_oldᵀ R'_old, R_new = R'_new Pᵀ.
    r_old = quaternion_to_matrix(scene.quaternions[0, :3])
    axes = r_old.transpose(-1, -2) @ t_old[:, :3, :3]
    r_new_original = t_new[:, :3, :3] @ axes.transpose(-1, -2)
    r_pred = quaternion_to_matrix(prediction.quaternions[0, :3])
    torch.testing.assert_close(r_pred, r_new_original, atol=1e-5, rtol=0.0)
    # Padded slot untouched.
    assert torch.equal(prediction.positions[0, 3], scene.positions[0, 3])
    assert torch.equal(prediction.quaternions[0, 3], scene.quaternions[0, 3])


@pytest.mark.official
def test_official_import_cli(tmp_path: Path) -> None:
    root = _official_dir()
    if root is None:
        pytest.skip("official SQPD-Net reference absent")
    from sqpd.service.cli import main

    assert main(["models", "import-official", str(root / "motion_2d_model_best.pkl"),
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    sidecar = read_sidecar(tmp_path / "dynamics")
    assert sidecar["frame_adapter"] == {"official_table_z": OFFICIAL_TABLE_Z}
    assert sidecar["kind"] == "dynamics"
    assert sidecar["tensors"]["count"] == 49
    assert sidecar["tensors"]["parameters"] == 972_356
    assert "import-official" in sidecar["training"]["command"]


# --------------------------------------------------------------------------- properties


def test_se2_equivariance() -> None:
    scene, start, direction = _scenes(seed=3)
    model = _random_model()
    alpha, shift = 0.7, torch.tensor([0.13, -0.05, 0.0], dtype=F64)
    rz = yaw_matrix(torch.tensor(alpha, dtype=F64))
    rotations = rz @ quaternion_to_matrix(scene.quaternions)
    moved = scene.with_poses(scene.positions @ rz.T + shift, matrix_to_quaternion(rotations))
    table = torch.full((scene.num_scenes,), 0.1, dtype=F64)
    with torch.no_grad():
        base = model(scene, start, direction, table)
        turned = model(moved, start @ rz.T + shift, direction @ rz.T, table)
    m = scene.mask
    assert float(base.delta[m].abs().max()) > 1e-3  # the random network is not trivial
    torch.testing.assert_close(turned.delta[m], base.delta[m], atol=1e-4, rtol=0.0)
    expected_p = base.positions @ rz.T + shift
    torch.testing.assert_close(turned.positions[m], expected_p[m], atol=1e-4, rtol=0.0)
    expected_r = rz @ quaternion_to_matrix(base.quaternions)
    torch.testing.assert_close(
        quaternion_to_matrix(turned.quaternions)[m], expected_r[m], atol=1e-4, rtol=0.0
    )


def test_padded_and_unpadded_scenes_predict_the_same() -> None:
    spec = SceneSpec(min_objects=3, max_objects=3, penetration=None)
    scene = random_scenes(4, spec, seed=5, dtype=F64)
    start, direction = _push_at_first_object(scene, torch.tensor([0.3, 1.9, -2.2, 2.9]), 0.0)
    b = scene.num_scenes
    junk = SceneBatch(
        torch.full((b, 2, 3), 0.07, dtype=F64),
        torch.full((b, 2, 2), 0.5, dtype=F64),
        torch.randn(b, 2, 3, dtype=F64),
        torch.randn(b, 2, 4, dtype=F64),
        torch.zeros(b, 2, dtype=torch.bool),
    )

    def cat(a: Tensor, c: Tensor) -> Tensor:  # padded slots at index 1 and at the end
        return torch.cat((a[:, :1], c[:, :1], a[:, 1:], c[:, 1:]), dim=1)

    names = ("sizes", "exponents", "positions", "quaternions", "mask")
    padded = SceneBatch(*(cat(getattr(scene, f), getattr(junk, f)) for f in names))
    real = torch.tensor([0, 2, 3])
    # In float64: padding changes the number of egos and columns, so the matrix products run
    # with other shapes, and BLAS blocks (and rounds) them differently on different CPUs: in
    # float32 that alone gives differences of several 1e-7 (seen: 4.8e-7 on one x86 CPU). In
    # float64 the same reordering stays near 1e-16, so a 1e-12 bound still means "the padded
    # slots change nothing" and no rounding-order luck is needed.
    model = _random_model(1).double()
    with torch.no_grad():
        plain = model(scene, start, direction, torch.zeros(b, dtype=F64))
        pad = model(padded, start, direction, torch.zeros(b, dtype=F64))
    assert plain.delta.dtype == F64
    torch.testing.assert_close(pad.delta[:, real], plain.delta, atol=1e-12, rtol=0.0)
    torch.testing.assert_close(pad.positions[:, real], plain.positions, atol=1e-12, rtol=0.0)
    torch.testing.assert_close(pad.quaternions[:, real], plain.quaternions, atol=1e-12, rtol=0.0)
    assert torch.equal(pad.positions[:, [1, 4]], padded.positions[:, [1, 4]])
    assert torch.equal(pad.delta[:, [1, 4]], torch.zeros(b, 2, 3, dtype=F64))


def test_encoding_is_table_height_invariant() -> None:
    scene, start, direction = _scenes(seed=7)
    lift = torch.tensor([0.0, 0.0, 0.05], dtype=F64)
    lifted = scene.with_poses(scene.positions + lift, scene.quaternions)
    table = torch.full((scene.num_scenes,), 0.1, dtype=F64)
    base = encode_push(scene, start, direction, table)
    high = encode_push(lifted, start + lift, direction, table + 0.05)
    torch.testing.assert_close(high.x, base.x, atol=1e-7, rtol=0.0)
    torch.testing.assert_close(high.a, base.a, atol=1e-7, rtol=0.0)
    # Heights are table-relative: the ego's row 3 is its centre's height above the table.
    m = scene.mask.reshape(-1)
    torch.testing.assert_close(
        base.x[m, 3, 0].double(), (scene.positions[..., 2] - 0.1).reshape(-1)[m], atol=1e-7, rtol=0
    )
    model = _random_model(2)
    with torch.no_grad():
        p0 = model(scene, start, direction, table)
        p1 = model(lifted, start + lift, direction, table + 0.05)
    torch.testing.assert_close(p1.delta, p0.delta, atol=1e-6, rtol=0.0)
    torch.testing.assert_close(p1.positions, p0.positions + lift, atol=1e-6, rtol=0.0)
    # The official adapter shifts only the heights.
    official = encode_push(scene, start, direction, table, adapter=FrameAdapter(0.243))
    torch.testing.assert_close(official.x[m, 3, 0], base.x[m, 3, 0] + 0.243, atol=1e-6, rtol=0)
    torch.testing.assert_close(official.a[:, 2][m], base.a[:, 2][m] + 0.243, atol=1e-6, rtol=0)


def _lying_box_scene() -> tuple[SceneBatch, Tensor, Tensor]:
    """One box lying on its side (original y-axis vertical) and one upright cylinder."""
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=F64)
    r_box = yaw_matrix(torch.tensor(0.4, dtype=F64)) @ tilt  # box y-axis → world z
    q = torch.stack((matrix_to_quaternion(r_box), torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64)))
    scene = SceneBatch(
        torch.tensor([[[0.05, 0.02, 0.03], [0.03, 0.03, 0.05]]], dtype=F64),
        torch.tensor([[[0.2, 0.2], [0.2, 1.0]]], dtype=F64),
        torch.tensor([[[0.0, 0.0, 0.02], [0.1, 0.05, 0.05]]], dtype=F64),
        q[None],
        torch.ones(1, 2, dtype=torch.bool),
    )
    direction = torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    return scene, torch.tensor([[0.0, -0.08, 0.01]], dtype=F64), direction


def test_axis_permutation_is_undone() -> None:
    scene, start, direction = _lying_box_scene()
    inputs = encode_push(scene, start, direction, 0.0)
    # The lying box's vertical axis is its original y-axis: a'3 = a2.
    assert float(inputs.sizes[0, 0, 2]) == pytest.approx(0.02)
    assert float(inputs.rotation[0, 0, 2, 2]) == pytest.approx(1.0)
    assert torch.allclose(inputs.x[0, 4:8, 0].double(), torch.tensor([0, 0, 0, 1.0], dtype=F64))
    # A zero prediction returns the input poses, in the original axes.
    positions, quaternions = apply_prediction(inputs, torch.zeros(2, 3))
    torch.testing.assert_close(positions, scene.positions)
    _rotation_close(quaternions, scene.quaternions, atol=1e-12)
    # Targets and apply_prediction are inverse: moving each object and reading back.
    shift = torch.tensor([[[0.03, 0.04, 0.0], [-0.01, 0.0, 0.0]]], dtype=F64)
    turn = yaw_matrix(torch.tensor([[0.3, -0.2]], dtype=F64))
    r_after = turn @ quaternion_to_matrix(scene.quaternions)
    q_after = matrix_to_quaternion(r_after)
    target = motion_targets(inputs, scene.positions + shift, q_after)
    torch.testing.assert_close(target[:, 2].double(), torch.tensor([0.3, -0.2], dtype=F64))
    positions, quaternions = apply_prediction(inputs, target.double())
    torch.testing.assert_close(positions, scene.positions + shift, atol=1e-7, rtol=0.0)
    _rotation_close(quaternions, q_after, atol=1e-7)


def test_shape_checks_name_the_argument() -> None:
    scene, start, direction = _scenes(seed=1, count=2)
    with pytest.raises(ValueError, match="push_start"):
        encode_push(scene, start[:1], direction, 0.0)
    with pytest.raises(ValueError, match="push_direction"):
        encode_push(scene, start, torch.tensor([[0.0, 0.0, 1.0]] * 2), 0.0)
    with pytest.raises(ValueError, match="table_z"):
        encode_push(scene, start, direction, torch.zeros(3))
    net = DynamicsNetwork()
    with pytest.raises(ValueError, match="x must"):
        net(torch.zeros(2, 12, 3), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="a must"):
        net(torch.zeros(2, 13, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="ego_dims"):
        DynamicsConfig(ego_dims=(64, 0))
    with pytest.raises(ValueError, match="unknown"):
        DynamicsConfig.from_dict({"width": 3})


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip_is_bit_exact(tmp_path: Path) -> None:
    model = _random_model(4)
    save_dynamics(tmp_path / "dyn", model, data_seed=11, data_hash="abc", command="sqpd train",
                  metrics={"val_loss": 0.5})  # fmt: skip
    loaded = load_dynamics(tmp_path / "dyn.safetensors")
    for key, value in model.network.state_dict().items():
        assert torch.equal(value, loaded.network.state_dict()[key]), key
    assert loaded.network.config == model.network.config
    assert loaded.adapter == FrameAdapter()
    sidecar = read_sidecar(tmp_path / "dyn")
    assert sidecar["format_version"] == 1
    assert sidecar["data"] == {"seed": 11, "hash": "abc"}
    assert sidecar["training"]["command"] == "sqpd train"
    assert sidecar["metrics"] == {"val_loss": 0.5}
    assert sidecar["architecture"]["config"] == DynamicsConfig().to_dict()
    scene, start, direction = _scenes(seed=2, count=2)
    table = torch.full((2,), 0.1, dtype=F64)
    with torch.no_grad():
        assert torch.equal(model(scene, start, direction, table).delta,
                           loaded(scene, start, direction, table).delta)  # fmt: skip


def test_mismatched_checkpoint_names_the_tensors(tmp_path: Path) -> None:
    model = _random_model(5)
    save_dynamics(tmp_path / "dyn", model)
    other = DynamicsNetwork(DynamicsConfig(ego_dims=(32, 128, 256)))
    with pytest.raises(ValueError, match=r"ego\.layers\.0\.weight.*\[64, 13\].*\[32, 13\]"):
        load_checkpoint(tmp_path / "dyn", other)
    state = model.network.state_dict()
    state.pop("action.layers.4.bias")
    state["extra.weight"] = torch.zeros(2)
    save_checkpoint(tmp_path / "partial", state, kind="dynamics",
                    architecture={"class": "DynamicsNetwork", "config": {}})  # fmt: skip
    with pytest.raises(ValueError, match=r"missing tensors \['action\.layers\.4\.bias'\]") as err:
        load_dynamics(tmp_path / "partial")
    assert "extra.weight" in str(err.value)
    # A sidecar whose config disagrees with the tensors.
    _, sidecar_path = checkpoint_paths(tmp_path / "dyn")
    sidecar = json.loads(sidecar_path.read_text())
    sidecar["architecture"]["config"]["head_hidden_dims"] = [256, 128]
    sidecar_path.write_text(json.dumps(sidecar))
    with pytest.raises(ValueError, match="position_head"):
        load_dynamics(tmp_path / "dyn")


def test_corrupted_checkpoint_gives_a_clear_error(tmp_path: Path) -> None:
    save_dynamics(tmp_path / "dyn", _random_model(6))
    tensor_path, sidecar_path = checkpoint_paths(tmp_path / "dyn")
    data = tensor_path.read_bytes()
    tensor_path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupted"):
        load_dynamics(tmp_path / "dyn")
    with pytest.raises(ValueError, match="corrupted"):  # safetensors' own check
        load_dynamics(tmp_path / "dyn", verify_hash=False)
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF
    tensor_path.write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="sha256"):
        load_dynamics(tmp_path / "dyn")
    tensor_path.write_bytes(data)
    sidecar_path.write_text(sidecar_path.read_text()[:40])
    with pytest.raises(ValueError, match="sidecar"):
        load_dynamics(tmp_path / "dyn")


# --------------------------------------------------------------------------- training


def test_training_steps_lower_the_loss() -> None:
    spec = SceneSpec(min_objects=1, max_objects=4, penetration=None)
    scene = random_scenes(8, spec, seed=9)
    angles = torch.linspace(-3.1, 3.1, 8)
    start, direction = _push_at_first_object(scene, angles, 0.0)
    # Synthetic outcome: the pushed object slides 5 cm along the push and turns 0.2 rad.
    shift = torch.zeros_like(scene.positions)
    shift[:, 0] = 0.05 * direction
    turn = torch.zeros(scene.mask.shape)
    turn[:, 0] = 0.2
    q_after = matrix_to_quaternion(yaw_matrix(turn) @ quaternion_to_matrix(scene.quaternions))
    torch.manual_seed(0)
    network = DynamicsNetwork()
    inputs = encode_push(scene, start, direction, 0.0)
    target = motion_targets(inputs, scene.positions + shift, q_after)
    optimiser = torch.optim.Adam(network.parameters(), lr=5e-4)
    losses = []
    for _ in range(40):
        loss = motion_loss(network(inputs.x, inputs.a), target, inputs.ego_mask)
        optimiser.zero_grad()
        torch.autograd.backward(loss)
        optimiser.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0]


def test_motion_loss_matches_the_formula() -> None:
    prediction = torch.tensor([[0.01, 0.02, 0.5], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]])
    target = torch.tensor([[0.0, 0.0, 0.0], [0.03, -0.04, math.pi], [0.0, 0.0, 0.0]])
    mask = torch.tensor([True, True, False])
    expected = ((0.01**2 + 0.02**2 + 0.1 * (1 - math.cos(0.5)) ** 2)
                + (0.03**2 + 0.04**2 + 0.1 * 4.0)) / 2  # fmt: skip
    assert float(motion_loss(prediction, target, mask)) == pytest.approx(expected, rel=1e-6)


# --------------------------------------------------------------------------- regression, fast path

#: Inputs and outputs of the implementation before the vectorised encoding and network (commit
#: f1487a7), for seeded scenes: upright scenes of 2–4 objects (padded), tilted and lying objects
#: with padded slots in between, and 8 objects. Written by ``_write_regression`` below.
REGRESSION = Path(__file__).with_name("dynamics_regression.json")
#: float32: the bundled checkpoint, identity adapter; float64: :func:`_he_network`, the official
#: adapter.
REGRESSION_TOLERANCE = {"float32": 1e-6, "float64": 1e-12}


def _he_network(seed: int) -> DynamicsNetwork:
    """A network (length_scale 10) with He-uniform weights and small biases drawn by numpy: its
    outputs depend strongly on its inputs, and it does not depend on torch's generator."""
    rng = np.random.default_rng(seed)
    network = DynamicsNetwork(DynamicsConfig(length_scale=10.0))
    state = {}
    for key, value in network.state_dict().items():
        bound = math.sqrt(6.0 / value.shape[1]) if value.ndim > 1 else 0.05
        state[key] = torch.from_numpy(rng.uniform(-bound, bound, tuple(value.shape))).float()
    network.load_state_dict(state)
    return network.eval()


#: The float32 checkpoint the regression reference was written with: the thesis-protocol network
#: (the bundled default until 2026-12-15), kept so that the reference keeps being checked.
REFERENCE_WEIGHTS = BUNDLED_WEIGHTS / "thesis" / "dynamics"


def _regression_model(kind: str) -> DynamicsModel:
    if kind == "float32":
        return load_dynamics(REFERENCE_WEIGHTS)
    return DynamicsModel(_he_network(0).double(), FrameAdapter(OFFICIAL_TABLE_Z))


def _regression_push(
    case: dict[str, Any], dtype: torch.dtype
) -> tuple[SceneBatch, Tensor, Tensor, Tensor]:
    """A case of :data:`REGRESSION`: (scene, push start, push direction, table heights)."""

    def t(key: str) -> Tensor:
        return torch.tensor(case[key], dtype=F64).to(dtype)

    scene = SceneBatch(
        t("sizes"), t("exponents"), t("positions"), t("quaternions"), torch.tensor(case["mask"])
    )
    return scene, t("push_start"), t("push_direction"), t("table_z")


def _regression_cases() -> dict[str, tuple[SceneBatch, Tensor, Tensor, Tensor]]:
    """The seeded inputs of :data:`REGRESSION` (float64)."""
    spec = SceneSpec(min_objects=2, max_objects=4, penetration=None, table_z=0.1)
    upright = random_scenes(3, spec, seed=11, dtype=F64)
    start, d = _push_at_first_object(upright, torch.tensor([-2.5, 0.4, 2.9], dtype=F64), 0.1)
    cases = {"upright": (upright, start, d, torch.full((3,), 0.1, dtype=F64))}
    rng = np.random.default_rng(12)
    b, n = 3, 6
    exponents = [[0.2, 0.2], [0.2, 1.0], [0.5, 0.8], [1.0, 1.005], [0.3, 0.7], [0.2, 0.2]]
    sizes = rng.uniform(0.015, 0.06, (b, n, 3))
    pos = np.concatenate((rng.uniform(-0.2, 0.2, (b, n, 2)), rng.uniform(0.0, 0.1, (b, n, 1))), -1)
    q = rng.normal(size=(b, n, 4))
    s, c = math.sin(math.pi / 4), math.cos(math.pi / 4)
    q[0, 0], q[1, 2] = [s, 0.0, 0.0, c], [0.0, s, 0.0, c]  # lying about x, y
    q[2, 0], q[2, 3] = [0.0, 0.0, 0.3, 0.95], [0.7, 0.1, -0.2, 0.1]  # unnormalised, upside down
    mask = np.ones((b, n), dtype=bool)
    mask[:, 1] = mask[:, 5] = mask[2, 4] = False

    def t(v: Any) -> Tensor:
        return torch.tensor(np.asarray(v), dtype=F64)

    tilted = SceneBatch(t(sizes), t(np.tile(exponents, (b, 1, 1))), t(pos), t(q), t(mask).bool())
    starts = np.concatenate((rng.uniform(-0.3, 0.3, (b, 2)), rng.uniform(0.0, 0.05, (b, 1))), -1)
    direction = t([[0.3, -1.2, 0.4], [-2.0, -0.1, -0.5], [0.01, 0.9, 0.0]])
    cases["tilted"] = (tilted, t(starts), direction, t([0.0, -0.02, 0.03]))
    spec8 = SceneSpec(min_objects=8, max_objects=8, penetration=None)
    eight = random_scenes(1, spec8, seed=13, dtype=F64)
    start, d = _push_at_first_object(eight, torch.tensor([1.1], dtype=F64), 0.0)
    cases["eight"] = (eight, start, d, torch.zeros(1, dtype=F64))
    return cases


def _write_regression(path: Path = REGRESSION) -> None:
    """Write :data:`REGRESSION` with the current implementation. Only for a change that is
    meant to change the model's outputs; the file holds the outputs of commit f1487a7."""
    tensors = REFERENCE_WEIGHTS.with_suffix(".safetensors")
    data: dict[str, Any] = {
        "about": "Inputs and outputs of the dynamics model before the vectorised encoding and "
        "network (commit f1487a7), written by _write_regression in tests/models/test_dynamics.py. "
        "float32: the bundled checkpoint (sha256 below), identity frame adapter; float64: "
        "_he_network(0).double(), FrameAdapter(0.243).",
        "float32_checkpoint_sha256": hashlib.sha256(tensors.read_bytes()).hexdigest(),
        "cases": {},
        "outputs": {},
    }
    cases = _regression_cases()
    for name, (scene, start, direction, table) in cases.items():
        data["cases"][name] = {
            **{k: getattr(scene, k).tolist() for k in ("sizes", "exponents", "positions")},
            "quaternions": scene.quaternions.tolist(),
            "mask": scene.mask.tolist(),
            "push_start": start.tolist(),
            "push_direction": direction.tolist(),
            "table_z": table.tolist(),
        }
    for kind in REGRESSION_TOLERANCE:
        model, dtype = _regression_model(kind), getattr(torch, kind)
        data["outputs"][kind] = {}
        for name, (scene, start, direction, table) in cases.items():
            with torch.no_grad():
                p = model(scene.to(dtype), start.to(dtype), direction.to(dtype), table.to(dtype))
            values = {"x": p.inputs.x, "a": p.inputs.a, "delta": p.delta}
            values.update(positions=p.positions, quaternions=p.quaternions)
            digits = ".9g" if kind == "float32" else ".17g"
            data["outputs"][kind][name] = {
                k: [
                    [float(f"{x:{digits}}") for x in v.double().reshape(-1).tolist()],
                    list(v.shape),
                ]
                for k, v in values.items()
            }
    path.write_text(json.dumps(data, separators=(",", ":")))


@pytest.fixture(scope="module")
def regression() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(REGRESSION.read_text())
    return data


@pytest.mark.parametrize("kind", sorted(REGRESSION_TOLERANCE))
@pytest.mark.parametrize("name", ["upright", "tilted", "eight"])
def test_outputs_match_the_previous_implementation(
    regression: dict[str, Any], kind: str, name: str
) -> None:
    if kind == "float32":
        tensors = REFERENCE_WEIGHTS.with_suffix(".safetensors").read_bytes()
        if hashlib.sha256(tensors).hexdigest() != regression["float32_checkpoint_sha256"]:
            pytest.skip("the bundled dynamics checkpoint changed since the reference was written")
    model, dtype = _regression_model(kind), getattr(torch, kind)
    scene, start, direction, table = _regression_push(regression["cases"][name], dtype)
    with torch.no_grad():
        prediction = model(scene, start, direction, table)
    positions, quaternions = model.predict(scene, start, direction, table)
    ours = {"x": prediction.inputs.x, "a": prediction.inputs.a, "delta": prediction.delta}
    ours.update(positions=positions, quaternions=quaternions)
    tolerance = REGRESSION_TOLERANCE[kind]
    for key, value in ours.items():
        flat, shape = regression["outputs"][kind][name][key]
        expected = torch.tensor(flat, dtype=F64).reshape(shape)
        assert value.dtype == dtype, key
        torch.testing.assert_close(value.double(), expected, atol=tolerance, rtol=0.0, msg=key)
    assert torch.equal(prediction.positions, positions)
    assert torch.equal(prediction.quaternions, quaternions)


def _module_forward(network: DynamicsNetwork, x: Tensor, a: Tensor) -> Tensor:
    """The network's forward through its modules (Conv1d on columns, Sequential MLPs,
    normalised orientation), as before the row-wise products."""
    cfg = network.config
    scale = x.new_ones(cfg.feature_dim)
    scale[1:4] = scale[8:11] = cfg.length_scale
    x = x * scale[None, :, None]
    a = torch.cat((a[:, :3] * cfg.length_scale, a[:, 3:]), dim=1)
    points = network.scene_point(x).masked_fill((x[:, 0, :] == 0).unsqueeze(1), float("-inf"))
    pooled = points.amax(dim=2)
    pooled = torch.where(torch.isinf(pooled), torch.zeros_like(pooled), pooled)
    feature = torch.cat(
        (network.ego(x[:, :, 0]), network.scene_global(pooled), network.action(a)), dim=1
    )
    position = network.position_head(feature) / cfg.length_scale
    orientation = torch.nn.functional.normalize(network.orientation_head(feature), dim=1)
    return torch.cat((position, torch.atan2(orientation[:, :1], orientation[:, 1:])), dim=1)


def _network_inputs(dtype: torch.dtype = F64) -> tuple[Tensor, Tensor]:
    """Encoded inputs of padded scenes (padded columns and egos included)."""
    spec = SceneSpec(min_objects=1, max_objects=4, penetration=None)
    scene = random_scenes(6, spec, seed=21, dtype=F64)
    start, d = _push_at_first_object(scene, torch.linspace(-3.0, 3.0, 6, dtype=F64), 0.0)
    inputs = encode_push(scene, start, d, 0.0, dtype=dtype)
    assert not bool(inputs.ego_mask.all())
    return inputs.x, inputs.a


def test_network_matches_its_modules_with_and_without_autograd() -> None:
    network = _he_network(3).double()
    x, a = _network_inputs()
    expected = _module_forward(network, x, a)
    with torch.inference_mode():
        torch.testing.assert_close(network(x, a), expected, atol=1e-12, rtol=0.0)
    out = network(x, a)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0.0)
    weights = torch.linspace(-1.0, 1.0, out.numel(), dtype=F64).reshape(out.shape)
    ours = torch.autograd.grad((out * weights).sum(), list(network.parameters()))
    theirs = torch.autograd.grad((expected * weights).sum(), list(network.parameters()))
    for name, g1, g2 in zip(dict(network.named_parameters()), ours, theirs, strict=True):
        torch.testing.assert_close(g1, g2, atol=1e-10, rtol=1e-10, msg=name)


def test_hooked_and_pruned_layers_are_called_as_modules() -> None:
    from torch.nn.utils import prune

    network = _he_network(4).double()
    x, a = _network_inputs()
    prune.random_unstructured(  # type: ignore[no-untyped-call]
        network.scene_point.layers[2], "weight", amount=0.5
    )
    calls: list[int] = []

    def halve(module: torch.nn.Module, args: tuple[Any, ...], output: Tensor) -> Tensor:
        calls.append(1)
        return 0.5 * output

    network.position_head.layers[4].register_forward_hook(halve)
    expected = _module_forward(network, x, a)
    calls.clear()
    with torch.no_grad():
        torch.testing.assert_close(network(x, a), expected, atol=1e-12, rtol=0.0)
    assert calls == [1]


def test_predict_returns_ordinary_tensors() -> None:
    scene, start, direction = _scenes(seed=4, count=3)
    model = _random_model(8)
    table = torch.full((3,), 0.1, dtype=F64)
    positions, quaternions = model.predict(scene, start, direction, table)
    assert not positions.is_inference()
    assert not quaternions.is_inference()
    with torch.no_grad():
        prediction = model(scene, start, direction, table)
    assert torch.equal(positions, prediction.positions)
    assert torch.equal(quaternions, prediction.quaternions)
    positions[:, :, 2] += 1.0  # callers may change them in place


def _reference_canonical_axes(
    rotation: Tensor, exponents: Tensor, direction_xy: Tensor
) -> tuple[Tensor, Tensor]:
    """The canonical frame rule written out per object (module docstring, step 1)."""
    b, n = rotation.shape[:2]
    axes = torch.zeros(b, n, 3, 3, dtype=rotation.dtype)
    order = torch.zeros(b, n, 3, dtype=torch.long)
    d = torch.cat((direction_xy, torch.zeros(b, 1, dtype=direction_xy.dtype)), dim=-1)
    for i in range(b):
        for j in range(n):
            r, (e1, e2) = rotation[i, j], exponents[i, j].tolist()
            up = r[2].tolist()
            k_z = max(range(3), key=lambda k: abs(up[k])) if abs(e1 - e2) < 0.01 else 2
            along = (d[i] @ r).tolist()  # r_k · d
            k_x = max((k for k in range(3) if k != k_z), key=lambda k: abs(along[k]))
            col_x = torch.eye(3, dtype=r.dtype)[k_x] * (-1.0 if along[k_x] < 0 else 1.0)
            col_z = torch.eye(3, dtype=r.dtype)[k_z] * (-1.0 if up[k_z] < 0 else 1.0)
            axes[i, j] = torch.stack((col_x, torch.linalg.cross(col_z, col_x), col_z), dim=-1)
            order[i, j] = torch.tensor([k_x, 3 - k_x - k_z, k_z])
    return axes, order


def test_canonical_axes_follow_the_rule() -> None:
    g = torch.Generator().manual_seed(5)
    b, n = 40, 5
    q = torch.randn(b, n, 4, generator=g, dtype=F64)
    q[:10, :, :2] = 0.0  # upright
    q[10:14, :, 1:3] = 0.0  # lying about x
    rotation = quaternion_to_matrix(q)
    exponents = torch.rand(b, n, 2, generator=g, dtype=F64) * 1.9 + 0.1
    exponents[::2, :, 1] = exponents[::2, :, 0] + 0.005  # box-like: any axis may be vertical
    angle = torch.rand(b, generator=g, dtype=F64) * 6.0 - 3.0
    direction = torch.stack((angle.cos(), angle.sin()), dim=-1)
    axes, order = canonical_axes(rotation, exponents, direction)
    expected_axes, expected_order = _reference_canonical_axes(rotation, exponents, direction)
    assert torch.equal(order, expected_order)
    assert torch.equal(axes, expected_axes)
    assert torch.allclose(torch.linalg.det(axes), torch.ones(b, n, dtype=F64))


def test_planar_yaw_is_the_planar_split_of_the_processed_pose() -> None:
    scene, start, direction = _scenes(seed=9)
    g = torch.Generator().manual_seed(9)
    q = torch.randn(scene.quaternions.shape, generator=g, dtype=F64)
    for s in (scene, scene.with_poses(scene.positions, q)):
        inputs = encode_push(s, start, direction, 0.1)
        yaw, _, _, _ = planar_split(inputs.rotation, inputs.position)
        turn = torch.remainder(inputs.planar_yaw - yaw + math.pi, 2 * math.pi) - math.pi
        assert float(turn[s.mask].abs().max()) < 1e-12
        assert float(inputs.planar_yaw.abs().max()) <= math.pi


def test_apply_prediction_without_turn_basis() -> None:
    scene, start, direction = _scenes(seed=6)
    inputs = encode_push(scene, start, direction, 0.1)
    g = torch.Generator().manual_seed(2)
    delta = torch.randn(scene.num_scenes * scene.mask.shape[1], 3, generator=g, dtype=F64)
    positions, quaternions = apply_prediction(inputs, delta)
    derived = apply_prediction(replace(inputs, turn_basis=None), delta)
    torch.testing.assert_close(derived[0], positions, atol=1e-12, rtol=0.0)
    torch.testing.assert_close(derived[1], quaternions, atol=1e-12, rtol=0.0)
    # The same as T'_old · M(Δ) with R_new = R'_new Pᵀ, written with matrices.
    m_rot, m_trans = planar_motion_matrix(delta.reshape(*scene.mask.shape, 3))
    p = inputs.position + (inputs.rotation @ m_trans[..., None])[..., 0]
    r = inputs.rotation @ m_rot @ inputs.axes.transpose(-1, -2)
    m = scene.mask
    torch.testing.assert_close(positions[m], p[m], atol=1e-12, rtol=0.0)
    torch.testing.assert_close(quaternion_to_matrix(quaternions)[m], r[m], atol=1e-12, rtol=0.0)


def test_non_finite_pushes_name_the_argument() -> None:
    scene, start, direction = _scenes(seed=1, count=2)
    bad = start.clone()
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="push_start must be finite"):
        encode_push(scene, bad, direction, 0.0)
    bad = direction.clone()
    bad[0, 2] = float("inf")
    with pytest.raises(ValueError, match="push_direction must be finite"):
        encode_push(scene, start, bad, 0.0)
    with pytest.raises(ValueError, match="table_z must be finite"):
        encode_push(scene, start, direction, torch.tensor([0.0, float("inf")]))
    big = start * 1e308  # finite, but their sum overflows: still accepted
    assert torch.isfinite(encode_push(scene, big, direction, 0.0, dtype=F64).a).any()


@pytest.mark.parametrize(("weights", "limit"), [("thesis/dynamics", 1000), ("dynamics", 1300)])
def test_predict_dispatches_few_operators(weights: str, limit: int) -> None:
    """One 4-object prediction: 1 896 ATen calls before the vectorised encoding and network
    (torch 2.13, nested calls included), about 700 after; the contact features of the default
    network add about 450 (630 before they were batched: 1 331 → 1 156 calls in all)."""
    from torch.profiler import ProfilerActivity, profile

    model = load_dynamics(BUNDLED_WEIGHTS / weights)
    scene = random_scenes(1, SceneSpec(min_objects=4, max_objects=4, penetration=None), 0)
    start, direction = _push_at_first_object(scene, torch.tensor([0.5]), 0.0)
    model.predict(scene, start, direction, torch.zeros(1))
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.predict(scene, start, direction, torch.zeros(1))
    calls = sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))
    assert calls < limit, calls
