"""Minimum-translation separation (evaluation.baselines.min_translation_separate); < 1 s."""

from __future__ import annotations

import pytest
import torch

from bench.baselines import matching_separation_bound, planar_translation
from sqpd.models.evaluation.baselines import fcl_max_penetration, min_translation_separate
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import boxes

TOLERANCE = 0.0005


def separated(scene: SceneBatch) -> tuple[SceneBatch, float]:
    """The scene after separation, and the total planar distance its objects moved (m)."""
    result = min_translation_separate(scene, tolerance=TOLERANCE)
    assert result.separated
    assert torch.equal(result.quaternions, scene.quaternions[0])
    assert torch.equal(result.positions[:, 2], scene.positions[0, :, 2])
    moved = scene.with_poses(result.positions[None], result.quaternions[None])
    return moved, planar_translation(scene.positions[0], result.positions, scene.mask[0])


def test_two_penetrating_boxes_move_apart_by_the_depth() -> None:
    scene = boxes([[0.05, 0.04, 0.03], [0.03, 0.05, 0.06]], [[0.0, 0.0], [0.07, 0.01]], [0.0, 0.0])
    bound = matching_separation_bound(scene)
    assert bound == pytest.approx(0.01, abs=1e-4)
    moved, travel = separated(scene)
    assert fcl_max_penetration(moved) <= TOLERANCE
    assert travel == pytest.approx(bound, rel=0.02)
    shift = moved.positions[0, :, :2] - scene.positions[0, :, :2]
    assert torch.allclose(shift, torch.tensor([[-0.005, 0.0], [0.005, 0.0]], dtype=torch.float64))


def test_turned_box_and_cylinder_separate_near_the_bound() -> None:
    scene = boxes([[0.05, 0.02, 0.03], [0.03, 0.03, 0.05]], [[0.0, 0.0], [0.06, 0.05]], [0.6, 0.0])
    scene.exponents[0, 1, 1] = 1.0  # the second object is a cylinder of radius 3 cm
    bound = matching_separation_bound(scene)
    assert bound > 0.002
    moved, travel = separated(scene)
    assert fcl_max_penetration(moved) <= TOLERANCE
    assert bound * 0.97 <= travel <= bound * 1.1


@pytest.mark.parametrize("objects", [3, 4])
def test_random_scenes_are_separated_and_padding_is_left_alone(objects: int) -> None:
    batch = random_scenes(
        6, SceneSpec(min_objects=2, max_objects=objects), seed=5, dtype=torch.float64
    )
    for b in range(batch.num_scenes):
        scene = batch.select(slice(b, b + 1))
        moved, travel = separated(scene)
        assert fcl_max_penetration(moved) <= TOLERANCE + 1e-6
        assert travel >= matching_separation_bound(scene) - TOLERANCE * objects
        padding = ~scene.mask[0]
        assert torch.equal(moved.positions[0][padding], scene.positions[0][padding])


def test_separate_scene_is_unchanged() -> None:
    scene = boxes([[0.02, 0.02, 0.02]] * 2, [[0.0, 0.0], [0.05, 0.0]], [0.0, 0.3])
    result = min_translation_separate(scene)
    assert result.separated
    assert result.iterations == 0
    assert result.max_depth == 0.0
    assert torch.equal(result.positions, scene.positions[0])
