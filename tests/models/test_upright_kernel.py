"""Both compiled stages in one call (models/upright_kernel.py) against the torch path of
repulse (the voxel loop in torch, then refinement.separate) and against the two compiled stages
called one after the other."""

from __future__ import annotations

import math

import numba
import pytest
import torch

from sqpd.models import refinement_kernel, upright_kernel
from sqpd.models.configs import Distance
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.repulsion_kernel import repulse_upright
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.upright_kernel import repulse_upright_surface
from tests.models.kernel_cases import scenes, torch_path

F64 = torch.float64


@pytest.fixture(autouse=True)
def serial_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    """The serial variant (see tests/models/test_refinement_kernel.py: numba's spinning OpenMP
    workers slow the torch reference on shared cores); the last test runs both."""
    monkeypatch.setattr(upright_kernel, "PARALLEL_MIN_SCENES", 10**9)


def both_stages(scene: SceneBatch, config: RepulsionConfig) -> RepulsionResult:
    b = scene.num_scenes
    wanted = torch.full((b,), config.tolerance, dtype=scene.dtype)
    coarse = wanted.clamp_min(config.coarse_tolerance)
    result = repulse_upright_surface(scene, config, config.balance, coarse, wanted)
    assert result is not None
    return result


def assert_same_result(ours: RepulsionResult, reference: RepulsionResult) -> None:
    """Equal steps and outcome; poses within 1e-9 m and rad, depths within 1e-12 m."""
    assert torch.equal(ours.iterations, reference.iterations)
    assert torch.equal(ours.converged, reference.converged)
    for name in ("positions", "quaternions", "displacement"):
        torch.testing.assert_close(
            getattr(ours, name), getattr(reference, name), rtol=0.0, atol=1e-9
        )
    for name in ("max_depth", "initial_max_depth"):
        torch.testing.assert_close(
            getattr(ours, name), getattr(reference, name), rtol=0.0, atol=1e-12
        )


@pytest.mark.parametrize("distance", ["normalized", "radial"])
@pytest.mark.parametrize(("objects", "batch", "seed"), [(2, 4, 1), (3, 4, 2), (4, 6, 3), (8, 2, 4)])
def test_both_stages_match_the_torch_path(
    distance: Distance, objects: int, batch: int, seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    scene = scenes(batch, objects, seed)
    config = RepulsionConfig(distance=distance)
    ours = both_stages(scene, config)
    assert_same_result(ours, torch_path(scene, config, monkeypatch))
    assert bool(ours.converged.all())
    assert bool((ours.max_depth <= config.tolerance).all())
    assert bool((ours.iterations > 0).all())  # the comparison is not vacuous


def test_repulse_takes_the_fused_call_and_it_equals_the_stages_one_by_one() -> None:
    scene = scenes(6, 4, seed=5)
    config = RepulsionConfig(balance=0.3, refine_iterations=12)
    ours = repulse(scene, config)
    assert_same_result(ours, both_stages(scene, config))
    # The two compiled stages called one after the other (rounded to the scene's poses in
    # between) land on the same poses.
    b = scene.num_scenes
    coarse = torch.full((b,), config.coarse_tolerance, dtype=F64)
    voxel = repulse_upright(scene, config, config.balance, coarse)
    assert voxel is not None
    moved = scene.with_poses(voxel.positions, voxel.quaternions)
    surface = refinement_kernel.separate_upright(
        moved, torch.full((b,), config.tolerance, dtype=F64), balance=0.3, iterations=12
    )
    assert surface is not None
    assert torch.equal(ours.iterations, voxel.iterations + surface.iterations)
    assert torch.equal(ours.converged, surface.separated)
    s, k, _ = scene.packed_index()
    xy = voxel.displacement[s, k, :2] + surface.xy
    torch.testing.assert_close(ours.displacement[s, k, :2], xy, rtol=0.0, atol=1e-12)


def test_tilted_scenes_and_bad_tolerances() -> None:
    scene = scenes(3, 3, seed=6)
    config = RepulsionConfig()
    tolerance = torch.full((3,), 0.001, dtype=F64)
    with pytest.raises(ValueError, match="coarse_tolerance"):
        repulse_upright_surface(scene, config, 0.0, tolerance[:2], tolerance)
    with pytest.raises(ValueError, match="tolerance"):
        repulse_upright_surface(scene, config, 0.0, tolerance, tolerance[:1])
    half = 0.05
    quaternions = scene.quaternions.clone()
    quaternions[1, 2] = torch.tensor([0.0, math.sin(half), 0.0, math.cos(half)], dtype=F64)
    tilted = scene.with_poses(scene.positions, quaternions)
    assert repulse_upright_surface(tilted, config, 0.0, tolerance, tolerance) is None


def test_padding_empty_scenes_and_float32() -> None:
    none = SceneObjects(*(torch.zeros((0, k), dtype=F64) for k in (3, 2, 3, 4)))
    apart = scenes(2, 3, seed=7, penetrating=False)
    penetrating = scenes(3, 3, seed=8)
    batch = SceneBatch.cat([apart, SceneBatch.from_list([none], 4, F64), penetrating.pad_to(4)])
    config = RepulsionConfig()
    ours = both_stages(batch, config)
    alone = both_stages(penetrating, config)
    assert int(ours.iterations[:3].abs().sum()) == 0
    assert torch.equal(ours.positions[:3], batch.positions[:3])  # bit-identical, unmoved
    assert torch.equal(ours.iterations[3:], alone.iterations)
    assert torch.equal(ours.displacement[3:, :3], alone.displacement)
    empty = SceneBatch.from_list([none, none], 2, F64)
    nothing = both_stages(empty, config)
    assert bool(nothing.converged.all())
    wide = both_stages(penetrating, config)
    narrow = both_stages(penetrating.to(torch.float32), config)
    assert narrow.positions.dtype == narrow.max_depth.dtype == torch.float32
    assert torch.equal(narrow.iterations, wide.iterations)
    torch.testing.assert_close(narrow.displacement, wide.displacement.float(), rtol=0, atol=1e-7)


def test_serial_and_parallel_variants_agree_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    if numba.get_num_threads() < 2:
        pytest.skip("needs two numba threads")
    scene = scenes(8, 4, seed=9)
    serial = both_stages(scene, RepulsionConfig())
    monkeypatch.setattr(upright_kernel, "PARALLEL_MIN_SCENES", 1)
    parallel = both_stages(scene, RepulsionConfig())
    for name in ("positions", "quaternions", "iterations", "converged", "max_depth"):
        assert torch.equal(getattr(serial, name), getattr(parallel, name)), name
