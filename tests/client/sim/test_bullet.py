"""The PyBullet engine (real PyBullet, DIRECT mode): building, settling, pushing, the dataset it
writes (same format as MuJoCo's, readable by the loaders) and determinism."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.bullet import BulletPhysics
from sqpd.client.sim.episode import Engine, SceneConfig, simulate_scene
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.client.sim.objects import ObjectSpec
from sqpd.client.sim.push import PushStatus, classify, execute_push, tilt_angles
from sqpd.client.sim.task import PushAction, yaw_quaternion
from sqpd.client.sim.world import PUSHER_RADIUS, TABLE_TOP, PhysicsParams

BOX = ObjectSpec("box", (0.05, 0.05, 0.08), 0.4, 737.0)
CYLINDER = ObjectSpec("cylinder", (0.03, 0.03, 0.10), 0.4, 585.0)


def _scene(yaws: tuple[float, float] = (0.3, 0.0)) -> BulletPhysics:
    ph = BulletPhysics.build([BOX, CYLINDER], PhysicsParams())
    z = TABLE_TOP + np.array([BOX.height, CYLINDER.height]) / 2.0
    pos = np.array([[0.35, -0.05, z[0]], [0.45, 0.08, z[1]]])
    ph.set_poses(pos, yaw_quaternion(np.array(yaws)))
    return ph


def test_a_scene_builds_and_settles_upright_with_xyzw_poses() -> None:
    ph = _scene()
    pos0, quat0 = ph.poses()
    assert pos0.shape == (2, 3)
    assert quat0.shape == (2, 4)
    # Scalar last: a yaw of 0.3 rad about z is (0, 0, sin 0.15, cos 0.15).
    np.testing.assert_allclose(quat0[0], [0.0, 0.0, np.sin(0.15), np.cos(0.15)], atol=1e-9)
    np.testing.assert_allclose(quat0[1], [0.0, 0.0, 0.0, 1.0], atol=1e-9)
    took = ph.settle()
    assert took < ph.params.settle_max_time
    assert ph.max_speed() < ph.params.settle_tol
    pos1, quat1 = ph.poses()
    assert np.all(tilt_angles(quat1) < np.deg2rad(1.0))
    np.testing.assert_allclose(pos1, pos0, atol=1e-3)
    assert ph.time == pytest.approx(took)
    view = ph.camera_view()
    np.testing.assert_allclose(view.poses()[0], pos1, atol=1e-9)


@pytest.mark.parametrize("k", [0, 3])
def test_a_push_moves_the_box_the_travel_minus_the_gap(k: int) -> None:
    ph = _scene(yaws=(k * np.pi / 4.0, 0.0))
    ph.settle()
    pos0, quat0 = ph.poses()
    angle = k * np.pi / 4.0
    d = np.array([np.cos(angle), np.sin(angle), 0.0])
    start = pos0[0] - (0.025 + 0.01 + 0.02) * d
    start[2] = TABLE_TOP + PUSHER_RADIUS + 0.002
    ph.set_pusher(start, angle)
    assert not ph.pusher_touches(0.001)
    ph.set_pusher(pos0[0], angle)
    assert ph.pusher_touches(0.0)
    execute_push(ph, PushAction(0, k, 0.02, start, 0.10, 0.075))
    pos1, quat1 = ph.poses()
    gap = 0.01 + 0.02 - PUSHER_RADIUS
    moved = pos1[0] - pos0[0]
    along = float(moved @ d)
    side = float(np.linalg.norm(moved - along * d))
    print(f"k={k}: {along * 100:.2f} cm along, {side * 100:.2f} cm aside; gap {gap * 100:.1f} cm")
    assert along == pytest.approx(0.10 - gap, abs=0.005)
    assert side < 0.01
    assert classify(pos0, quat0, pos1, quat1) == (PushStatus.OK, True)
    np.testing.assert_allclose(pos1[1], pos0[1], atol=1e-4)  # the cylinder was not touched


def _records(root: Path) -> dict[str, NDArray[Any]]:
    manifest = fmt.read_manifest(root)
    shards = [
        fmt.read_shard(root / s["file"]) for v in manifest["splits"].values() for s in v["shards"]
    ]
    return {k: np.concatenate([np.asarray(s[k]) for s in shards]) for k in fmt.RECORD_FIELDS}


def _generate(out: Path, engine: Engine) -> dict[str, NDArray[Any]]:
    cfg = GenerateConfig(
        out=out, seed=5, train=0, val=0, test=3, object_counts=(1, 2, 3), progress=False,
        engine=engine,
    )  # fmt: skip
    generate(cfg)
    return _records(out)


def test_a_pybullet_dataset_has_the_mujoco_format_and_loads(tmp_path: Path) -> None:
    bullet = _generate(tmp_path / "bullet", "pybullet")
    mujoco = _generate(tmp_path / "mujoco", "mujoco")
    assert bullet.keys() == mujoco.keys()
    for key in bullet:
        assert bullet[key].shape == mujoco[key].shape, key
        assert bullet[key].dtype == mujoco[key].dtype, key
    # Same seeds, same rng streams: the same objects and, here, the same pushes.
    np.testing.assert_array_equal(bullet["object_dims"], mujoco["object_dims"])
    assert bullet["status"].tolist() == [0, 0, 0]
    settings = json.loads((tmp_path / "bullet" / fmt.SETTINGS).read_text())
    assert settings["engine"] == "pybullet"
    assert "engine" not in json.loads((tmp_path / "mujoco" / fmt.SETTINGS).read_text())
    assert fmt.read_manifest(tmp_path / "bullet")["settings"]["engine"] == "pybullet"
    pytest.importorskip("torch")
    from sqpd.models.data import load_split_arrays

    arrays = load_split_arrays(tmp_path / "bullet", "test", ("positions_after", "cloud_before"))
    assert arrays["positions_after"].shape == (3, 4, 3)
    assert arrays["cloud_before"].shape == (3, 2048, 3)


def test_same_seed_same_pybullet_scene_bit_for_bit() -> None:
    cfg = SceneConfig(n_objects=3, pushes=2)
    a = simulate_scene(cfg, seed=3, split_code=2, scene_index=4, engine="pybullet")
    b = simulate_scene(cfg, seed=3, split_code=2, scene_index=4, engine="pybullet")
    for ra, rb in zip(a, b, strict=True):
        for key in ra:
            np.testing.assert_array_equal(ra[key], rb[key], err_msg=key)


def test_mujoco_generation_does_not_import_pybullet() -> None:
    code = (
        "import sys\n"
        "from sqpd.client.sim.episode import Engine, SceneConfig, simulate_scene\n"
        "import sqpd.client.sim.generate\n"
        "simulate_scene(SceneConfig(n_objects=1), 0, 2, 0)\n"
        "assert 'pybullet' not in sys.modules\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
