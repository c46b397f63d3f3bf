"""World, task and push: determinism, redrawn starts, statuses, contact without penetration."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.client.sim.objects import (
    MaterialRanges,
    ObjectSpec,
    footprint_polygon,
    polygons_overlap,
    sample_object,
    sample_surface,
)
from sqpd.client.sim.push import PushStatus, classify, execute_push
from sqpd.client.sim.task import (
    PUSH_OFFSETS,
    PlacementConfig,
    PushAction,
    sample_placement,
    sample_push,
    yaw_quaternion,
)
from sqpd.client.sim.world import PUSHER_RADIUS, TABLE_TOP, Physics, PhysicsParams

BOX = ObjectSpec("box", (0.05, 0.05, 0.08), 0.4, 737.0)


def _two_boxes(gap: float) -> Physics:
    ph = Physics.build([BOX, BOX], PhysicsParams())
    z = TABLE_TOP + 0.04
    ph.set_poses(np.array([[0.35, 0.0, z], [0.40 + gap, 0.0, z]]), yaw_quaternion(np.zeros(2)))
    ph.settle()
    return ph


def test_same_seed_same_scene_bit_for_bit() -> None:
    cfg = SceneConfig(n_objects=3, pushes=2)
    a = simulate_scene(cfg, seed=3, split_code=0, scene_index=5)
    b = simulate_scene(cfg, seed=3, split_code=0, scene_index=5)
    for ra, rb in zip(a, b, strict=True):
        for key in ra:
            np.testing.assert_array_equal(ra[key], rb[key], err_msg=key)
    c = simulate_scene(cfg, seed=3, split_code=0, scene_index=6)
    assert not np.array_equal(a[0]["positions_before"], c[0]["positions_before"])


def test_a_sequence_continues_from_the_previous_push() -> None:
    recs = simulate_scene(SceneConfig(n_objects=2, pushes=3), seed=0, split_code=3, scene_index=1)
    assert [int(r["step"]) for r in recs] == [0, 1, 2]
    for prev, nxt in itertools.pairwise(recs):
        expected = "positions_after" if int(prev["status"]) == 0 else "positions_before"
        np.testing.assert_array_equal(prev[expected], nxt["positions_before"])


def test_placement_does_not_overlap_and_stays_in_the_workspace() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        objs = [sample_object(rng, "known", MaterialRanges()) for _ in range(4)]
        pos, yaw = sample_placement(objs, rng, PlacementConfig())
        polys = [footprint_polygon(o, pos[i, :2], yaw[i]) for i, o in enumerate(objs)]
        for i in range(4):
            for j in range(i + 1, 4):
                assert not polygons_overlap(polys[i], polys[j])
        np.testing.assert_allclose(pos[:, 2], TABLE_TOP + np.array([o.height for o in objs]) / 2)


def test_object_sizes_span_the_official_ranges() -> None:
    rng = np.random.default_rng(0)
    objs = [
        sample_object(rng, s, MaterialRanges()) for s in ("known", "unknown") for _ in range(400)
    ]
    boxes = np.array([o.dims for o in objs if o.kind == "box"])
    cyl = np.array([o.dims for o in objs if o.kind == "cylinder"])
    assert boxes.min() == pytest.approx(0.02)
    assert boxes.max() == pytest.approx(0.19)
    assert cyl[:, 0].min() == pytest.approx(0.02)
    assert cyl[:, 0].max() == pytest.approx(0.044)
    assert cyl[:, 2].min() == pytest.approx(0.03)
    assert cyl[:, 2].max() == pytest.approx(0.20)
    frictions = np.array([o.friction for o in objs])
    assert frictions.min() >= 0.3
    assert frictions.max() <= 0.5


def test_surface_samples_lie_on_the_surface() -> None:
    rng = np.random.default_rng(0)
    pts, normals = sample_surface(BOX, 500, rng)
    on_face = np.isclose(np.abs(pts), np.array(BOX.dims) / 2).any(axis=1)
    assert on_face.all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    cyl = ObjectSpec("cylinder", (0.03, 0.03, 0.1), 0.4, 585.0)
    pts, _ = sample_surface(cyl, 500, rng)
    side = np.isclose(np.linalg.norm(pts[:, :2], axis=1), 0.03)
    cap = np.isclose(np.abs(pts[:, 2]), 0.05)
    assert (side | cap).all()


def test_push_starts_never_touch_an_object() -> None:
    ph = _two_boxes(0.03)
    rng = np.random.default_rng(0)
    for _ in range(30):
        action = sample_push(ph, rng)
        assert action is not None
        ph.set_pusher(action.start, action.angle)
        assert not ph.pusher_touches(0.001)
        a = ph.objects[action.object_index].sq_size
        pos, _ = ph.poses()
        dist = np.linalg.norm((pos[action.object_index] - action.start)[:2])
        assert any(np.isclose(dist, min(a[0], a[1]) + 0.01 + o) for o in PUSH_OFFSETS)
        assert TABLE_TOP < action.start[2] < TABLE_TOP + BOX.height - 0.02 + PUSHER_RADIUS
        assert action.direction_index in range(8)


def test_no_start_when_every_draw_collides() -> None:
    ph = _two_boxes(0.0)
    # A clearance of 1 m can never be met, so every draw is refused.
    assert sample_push(ph, np.random.default_rng(0), attempts=5, clearance=1.0) is None


def test_pushing_a_box_into_another_moves_both_without_penetration() -> None:
    torch = pytest.importorskip("torch")
    from sqpd.models.penetration import max_penetration_depth

    ph = _two_boxes(0.02)
    pos0, quat0 = ph.poses()
    start = np.array([pos0[0, 0] - 0.045, 0.0, TABLE_TOP + 0.02])
    execute_push(ph, PushAction(0, 0, 0.01, start, 0.10, 0.075))
    pos1, quat1 = ph.poses()
    status, moved = classify(pos0, quat0, pos1, quat1)
    assert status == PushStatus.OK
    assert moved
    assert pos1[1, 0] - pos0[1, 0] > 0.01, "the second box was pushed along"
    size = torch.tensor(np.array([BOX.sq_size, BOX.sq_size]))
    expo = torch.tensor(np.array([BOX.sq_exponents, BOX.sq_exponents]))
    depth = max_penetration_depth(size, expo, torch.tensor(pos1), torch.tensor(quat1), 0.001)
    assert float(depth.max()) <= 0.001
    d = ph.data
    contact = [
        c.dist for c in d.contact[: d.ncon] if {c.geom1, c.geom2} == set(ph.object_geoms.tolist())
    ]
    assert min(contact, default=0.0) > -0.001, "MuJoCo's own contact penetration"


def test_status_of_tipped_dropped_and_wandering_objects() -> None:
    pos = np.array([[0.40, 0.0, TABLE_TOP + 0.04]])
    up = np.array([[0.0, 0.0, 0.0, 1.0]])
    side = np.array([[np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)]])
    assert classify(pos, up, pos + np.array([0.02, 0.0, 0.0]), up) == (PushStatus.OK, True)
    assert classify(pos, up, pos, up) == (PushStatus.OK, False)
    assert classify(pos, up, pos, side)[0] == PushStatus.TIPPED
    assert classify(pos, up, pos + np.array([0.0, 0.0, 0.01]), up)[0] == PushStatus.TIPPED
    assert classify(pos, up, np.array([[0.40, 0.0, 0.1]]), up)[0] == PushStatus.DROPPED
    assert (
        classify(pos, up, np.array([[0.40, -0.30, TABLE_TOP + 0.04]]), up)[0]
        == PushStatus.LEFT_WORKSPACE
    )


def test_a_tall_thin_box_pushed_high_tips_and_is_recorded() -> None:
    tall = ObjectSpec("box", (0.02, 0.10, 0.19), 0.5, 737.0)
    ph = Physics.build([tall], PhysicsParams())
    ph.set_poses(np.array([[0.40, 0.0, TABLE_TOP + 0.095]]), yaw_quaternion(np.zeros(1)))
    ph.settle()
    pos0, quat0 = ph.poses()
    start = np.array([0.40 - 0.03, 0.0, TABLE_TOP + 0.16])
    execute_push(ph, PushAction(0, 0, 0.0, start, 0.10, 0.075))
    status, _ = classify(pos0, quat0, *ph.poses())
    assert status in (PushStatus.TIPPED, PushStatus.DROPPED)
