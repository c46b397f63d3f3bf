"""Checks of the repulsion benchmark's baselines (bench/baselines.py); about 5 s in all."""

from __future__ import annotations

import pytest
import torch

from bench.baselines import (
    algorithm1_loop,
    fcl_max_penetration,
    matching_separation_bound,
    minimum_separating_translation,
    mujoco_depenetrate,
    planar_translation,
)
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import boxes


@pytest.mark.parametrize(("objects", "index"), [(2, 0), (3, 1), (3, 3)])
def test_loop_transcription_matches_repulse(objects: int, index: int) -> None:
    batch = random_scenes(
        4, SceneSpec(min_objects=objects, max_objects=objects), seed=7, dtype=torch.float64
    )
    scene = batch.select(slice(index, index + 1))
    config = RepulsionConfig(voxel_size=0.01, stopping="voxel", tolerance=0.005)
    ours = repulse(scene, config)
    loop = algorithm1_loop(scene, config)
    assert int(ours.iterations[0]) == loop.iterations
    assert bool(ours.converged[0]) == loop.converged
    assert torch.allclose(ours.positions[0], loop.positions, atol=1e-5, rtol=0)
    assert torch.allclose(ours.displacement[0], loop.displacement, atol=1e-5, rtol=0)
    assert float(ours.max_depth[0]) == pytest.approx(loop.max_depth, abs=1e-7)


def test_loop_transcription_matches_repulse_float32_with_steps() -> None:
    batch = random_scenes(7, SceneSpec(min_objects=3, max_objects=3), seed=3)
    scene = batch.select(slice(6, 7))
    config = RepulsionConfig(voxel_size=0.01, stopping="voxel", tolerance=0.002)
    ours = repulse(scene, config)
    loop = algorithm1_loop(scene, config)
    assert loop.iterations >= 3  # a scene that takes several steps
    assert int(ours.iterations[0]) == loop.iterations
    assert torch.allclose(ours.positions[0], loop.positions, atol=1e-5, rtol=0)


def test_mujoco_separates_overlapping_boxes() -> None:
    scene = boxes([[0.05, 0.05, 0.05]] * 2, [[0.0, 0.0], [0.09, 0.0]], [0.0, 0.0])
    result = mujoco_depenetrate(scene)
    assert result.separated
    assert 0 < result.steps < 2000
    moved = scene.with_poses(result.positions[None], result.quaternions[None])
    assert fcl_max_penetration(moved) < 0.001
    # With friction 0.5 the boxes slide apart along x by about the overlap, not much more.
    travel = planar_translation(scene.positions[0], result.positions, scene.mask[0])
    assert 0.009 < travel < 0.02


def test_fcl_minimum_translation_of_one_centimetre_overlap() -> None:
    scene = boxes([[0.05, 0.04, 0.03], [0.03, 0.05, 0.06]], [[0.0, 0.0], [0.07, 0.01]], [0.0, 0.0])
    assert minimum_separating_translation(scene) == pytest.approx(0.01, abs=1e-4)
    assert matching_separation_bound(scene) == pytest.approx(0.01, abs=1e-4)
    assert fcl_max_penetration(scene) == pytest.approx(0.01, abs=1e-4)


def test_matching_bound_is_below_pair_sum_when_pairs_share_an_object() -> None:
    # Two small boxes both 1 cm into the right face of a long box: moving the long box 1 cm
    # to the left separates all, so the pair sum (2 cm) is not a bound; the matching bound is.
    scene = boxes(
        [[0.05, 0.15, 0.05], [0.03, 0.03, 0.05], [0.03, 0.03, 0.05]],
        [[0.0, 0.0], [0.07, 0.08], [0.07, -0.08]],
        [0.0, 0.0, 0.0],
    )
    assert minimum_separating_translation(scene) == pytest.approx(0.02, abs=1e-4)
    assert matching_separation_bound(scene) == pytest.approx(0.01, abs=1e-4)
