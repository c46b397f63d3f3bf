"""service/core.py's wire ↔ tensor conversions: ``wire_scene`` pads ragged wire scenes exactly as
``SceneBatch.from_list`` pads their object tensors."""

from __future__ import annotations

import math

import pytest
import torch

from sqpd.client.schema import COORDINATE_MAX, SceneObject
from sqpd.models.scene import SceneBatch
from sqpd.service.core import DTYPE, _out_of_range, _scene_objects, _wire_poses, wire_scene
from tests.service.helpers import scene_objects


def test_wire_scene_pads_ragged_scenes_as_from_list() -> None:
    scenes = [
        [SceneObject.model_validate(o) for o in scene_objects(k, seed=k, penetrating=False)]
        if k
        else []
        for k in (2, 0, 3, 1)
    ]
    made = wire_scene(scenes)
    expected = SceneBatch.from_list([_scene_objects(s) for s in scenes], dtype=DTYPE)
    for name in ("sizes", "exponents", "positions", "quaternions", "mask"):
        assert torch.equal(getattr(made, name), getattr(expected, name)), name
    assert made.counts.tolist() == [2, 0, 3, 1]
    assert made.dtype == DTYPE


def test_wire_scene_of_empty_scenes_has_one_placeholder_slot() -> None:
    made = wire_scene([[], []])
    assert tuple(made.mask.shape) == (2, 1)
    assert not bool(made.mask.any())


def test_wire_poses_replace_what_no_answer_may_hold_and_keep_the_rest() -> None:
    inf, nan = float("inf"), float("nan")
    positions = torch.tensor(
        [[[0.1, -0.2, 0.3], [nan, 0.0, 0.0], [inf, -inf, 0.0], [1e9, 0.0, 0.0]]]
    )
    quaternions = torch.tensor(
        [[[0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.0, 0.0], [inf, 0.0, 0.0, 1.0], [nan, 0, 0, 1.0]]]
    )
    poses = _wire_poses(positions, quaternions, [4])[0]
    assert poses[0].position == pytest.approx((0.1, -0.2, 0.3))
    assert poses[0].orientation == pytest.approx((0.0, 0.0, 0.6, 0.8))
    for pose in poses[1:]:
        assert all(math.isfinite(v) and abs(v) <= COORDINATE_MAX for v in pose.position)
        assert math.isclose(math.hypot(*pose.orientation), 1.0, rel_tol=1e-9)
    assert poses[1].orientation == (0.0, 0.0, 0.0, 1.0)  # a zero quaternion: the identity
    assert poses[2].position[:2] == (COORDINATE_MAX, -COORDINATE_MAX)
    assert _out_of_range(SceneBatch._of_checked(
        torch.ones(1, 4, 3), torch.ones(1, 4, 2), positions, quaternions,
        torch.tensor([[True, False, False, False]]),
    )) == [False]  # fmt: skip
    assert _out_of_range(SceneBatch._of_checked(
        torch.ones(1, 4, 3), torch.ones(1, 4, 2), positions, quaternions,
        torch.tensor([[True, True, False, False]]),
    )) == [True]  # fmt: skip


def test_wire_poses_normalise_the_quaternions() -> None:
    quaternions = torch.tensor([[[0.0, 0.0, 1.2, 1.6]]])
    pose = _wire_poses(torch.zeros(1, 1, 3), quaternions, [1])[0][0]
    assert pose.orientation == pytest.approx((0.0, 0.0, 0.6, 0.8))
