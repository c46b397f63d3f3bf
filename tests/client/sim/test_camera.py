"""Ray-cast camera: coarse-to-fine equals a full scan, labels, crop, noise, resampling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sqpd.client.sim.camera import (
    CloudConfig,
    Extrinsics,
    Intrinsics,
    RayCamera,
    official_camera,
    resample,
)
from sqpd.client.sim.objects import ObjectSpec
from sqpd.client.sim.task import yaw_quaternion
from sqpd.client.sim.world import TABLE_TOP, Physics, PhysicsParams


@pytest.fixture(scope="module")
def physics() -> Physics:
    objects = [
        ObjectSpec("box", (0.06, 0.04, 0.10), 0.4, 737.0),
        ObjectSpec("cylinder", (0.03, 0.03, 0.08), 0.4, 585.0),
        ObjectSpec("box", (0.02, 0.10, 0.13), 0.4, 737.0),
    ]
    ph = Physics.build(objects, PhysicsParams())
    pos = np.array([[0.40, 0.0, 0.0], [0.48, 0.08, 0.0], [0.32, -0.1, 0.0]])
    pos[:, 2] = TABLE_TOP + np.array([o.height for o in objects]) / 2
    ph.set_poses(pos, yaw_quaternion(np.array([0.3, 0.0, 1.2])))
    return ph


def test_official_camera_looks_49_degrees_down() -> None:
    cam = official_camera()
    forward = np.array(cam.extrinsics.rotation)[:, 2]
    assert np.rad2deg(np.arcsin(-forward[2])) == pytest.approx(49.5, abs=0.5)
    assert cam.intrinsics.fx == pytest.approx(640 / 2 / np.tan(np.deg2rad(37.5)))
    rot = np.array(cam.extrinsics.rotation)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_coarse_to_fine_scan_equals_the_full_scan(physics: Physics) -> None:
    rng = np.random.default_rng(0)
    fast = RayCamera([official_camera()], CloudConfig())
    full = RayCamera([official_camera()], CloudConfig(remove_table=False))
    p1, l1 = fast.scan(physics, rng)
    p2, l2 = full.scan(physics, rng)
    keep = p2[:, 2] >= TABLE_TOP + 0.002
    np.testing.assert_array_equal(p1, p2[keep])
    np.testing.assert_array_equal(l1, l2[keep])
    assert fast.last_ray_count < full.last_ray_count / 4
    assert set(np.unique(l2)) == {0, 1, 2, 3}


def test_points_are_cropped_and_off_the_table(physics: Physics) -> None:
    cfg = CloudConfig()
    pts, labels = RayCamera([official_camera()], cfg).scan(physics, np.random.default_rng(0))
    assert np.all(pts >= np.array(cfg.crop_min))
    assert np.all(pts <= np.array(cfg.crop_max))
    assert np.all(pts[:, 2] >= TABLE_TOP + cfg.table_clearance)
    assert np.all(labels >= 1)
    counts = np.bincount(labels)[1:]
    assert np.all(counts > 500), counts


def test_the_pusher_is_invisible(physics: Physics) -> None:
    cam = RayCamera([official_camera()], CloudConfig())
    p1, _ = cam.scan(physics, np.random.default_rng(0))
    physics.set_pusher((0.40, -0.05, 0.26))
    p2, _ = cam.scan(physics, np.random.default_rng(0))
    physics.park_pusher()
    np.testing.assert_array_equal(p1, p2)


def test_noise_and_dropout(physics: Physics) -> None:
    clean = RayCamera([official_camera()], CloudConfig())
    noisy = RayCamera([official_camera()], CloudConfig(depth_noise_std=0.002, dropout=0.3))
    p1, _ = clean.scan(physics, np.random.default_rng(0))
    p2, _ = noisy.scan(physics, np.random.default_rng(0))
    assert 0.6 * len(p1) < len(p2) < 0.8 * len(p1)


def test_two_cameras_see_more_than_one(physics: Physics) -> None:
    side = dataclasses.replace(
        official_camera(),
        extrinsics=Extrinsics.look((0.405, -0.7, 0.7), (0.0, 0.7, -0.45)),
        name="side",
    )
    one, _ = RayCamera([official_camera()], CloudConfig()).scan(physics, np.random.default_rng(0))
    two, _ = RayCamera([official_camera(), side], CloudConfig()).scan(
        physics, np.random.default_rng(0)
    )
    assert len(two) > len(one) * 1.3


def test_intrinsics_from_fov() -> None:
    k = Intrinsics.from_hfov(320, 240, 75.0)
    assert k.fx == pytest.approx(208.5, abs=0.1)
    assert (k.cx, k.cy) == (160.0, 120.0)


@pytest.mark.parametrize("n", [10, 2048, 5000])
def test_resample_never_invents_points(n: int) -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2048, 3))
    labels = rng.integers(1, 5, size=2048).astype(np.int16)
    src = pts[:n] if n <= 2048 else pts
    out, lab = resample(src, labels[: len(src)], 2048, rng)
    assert out.shape == (2048, 3)
    assert lab.shape == (2048,)
    rows = {tuple(p) for p in src}
    assert all(tuple(p) in rows for p in out)
    if len(src) >= 2048:
        assert len({tuple(p) for p in out}) == 2048
    else:
        assert len({tuple(p) for p in out}) == len(src)


def test_resample_of_nothing_fails() -> None:
    with pytest.raises(ValueError, match="empty cloud"):
        resample(np.zeros((0, 3)), np.zeros(0, dtype=np.int16), 16, np.random.default_rng(0))
