"""The compiled repulsion loop against the torch analytic path it replaces for upright scenes."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from sqpd.models import repulsion_kernel
from sqpd.models.columns import (
    ColumnObjects,
    candidate_points,
    column_candidates,
    planar_gradient,
    upright_objects,
    voxel_depth_gradient,
    voxel_depths,
)
from sqpd.models.configs import Distance
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.repulsion_kernel import evaluate_upright, repulse_upright
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.scene_builder import SceneSpec, random_scenes

F64 = torch.float64
DISTANCES: tuple[Distance, ...] = ("normalized", "radial")
#: The voxel stage alone, to the thesis's 5 mm: what the kernel computes (the surface stage that
#: repulse runs after it by default is not the kernel's).
VOXEL = RepulsionConfig(stopping="voxel", tolerance=0.005)


def scenes(batch: int, objects: int, seed: int, penetrating: bool = True) -> SceneBatch:
    """``batch`` float64 scenes of exactly ``objects`` objects (penetrating 2–20 mm as placed)."""
    spec = SceneSpec(
        min_objects=objects,
        max_objects=objects,
        penetration=(0.002, 0.02) if penetrating else None,
    )
    return random_scenes(batch, spec, seed, dtype=F64)


def reference_evaluation(
    scene: SceneBatch, voxel_size: float, distance: Distance
) -> tuple[ColumnObjects, torch.Tensor, torch.Tensor]:
    """The torch column path's first evaluation (as in ``_repulse_analytic``): the packed
    objects, (B,) deepest depths and (B, N, 3) ∇V."""
    objects = ColumnObjects.from_scene(scene, voxel_size)
    rotations = quaternion_to_matrix(scene.quaternions[objects.scene, objects.slot])
    positions = scene.positions[objects.scene, objects.slot]
    pairs = objects.candidate_pairs(positions)
    pairs, candidates = column_candidates(
        objects, pairs, rotations, positions, upright_objects(rotations)
    )
    voxel_pair, points, shape = candidate_points(candidates, voxel_size)
    terms = voxel_depths(points, shape, distance)
    entry_scene = objects.scene[pairs[:, 0]][voxel_pair]
    deepest = torch.zeros(scene.num_scenes, dtype=F64).scatter_reduce(
        0, entry_scene, terms.depth, reduce="amax"
    )
    count = objects.sizes.shape[0]
    grad = planar_gradient(
        pairs, rotations, positions, voxel_pair, points, voxel_depth_gradient(terms), count
    )
    gradient = torch.zeros((*scene.mask.shape, 3), dtype=F64)
    gradient[objects.scene, objects.slot] = grad * voxel_size**3
    return objects, deepest, gradient


def kernel(
    scene: SceneBatch,
    config: RepulsionConfig,
    beta: float | None = None,
    tolerance: torch.Tensor | None = None,
) -> RepulsionResult:
    """:func:`repulse_upright` with repulse's defaults: β and the tolerance of ``config``."""
    if tolerance is None:
        tolerance = torch.full((scene.num_scenes,), config.tolerance, dtype=scene.dtype)
    result = repulse_upright(scene, config, config.balance if beta is None else beta, tolerance)
    assert result is not None
    return result


def assert_same_result(ours: RepulsionResult, torch_path: RepulsionResult) -> None:
    """Equal iterations and convergence; poses within 1e-9 m and 1e-9 rad."""
    assert torch.equal(ours.iterations, torch_path.iterations)
    assert torch.equal(ours.converged, torch_path.converged)
    positions, quaternions = torch_path.positions, torch_path.quaternions
    torch.testing.assert_close(ours.positions, positions, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(ours.displacement, torch_path.displacement, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(ours.quaternions, quaternions, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(ours.max_depth, torch_path.max_depth, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(
        ours.initial_max_depth, torch_path.initial_max_depth, rtol=0.0, atol=1e-12
    )


@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize(("objects", "seed"), [(2, 1), (4, 2), (4, 3), (8, 4)])
@pytest.mark.parametrize("voxel_size", [0.005, 0.01])
def test_one_evaluation_matches_the_torch_column_path(
    distance: Distance, objects: int, seed: int, voxel_size: float
) -> None:
    scene = scenes(16, objects, seed)
    reference, deepest, gradient = reference_evaluation(scene, voxel_size, distance)
    ours = evaluate_upright(scene, voxel_size, distance)
    # The same voxels: the kernel's column layout is geometry.voxel_columns'.
    assert torch.equal(ours.objects.columns.half, reference.columns.half)
    assert torch.equal(ours.objects.columns.first, reference.columns.first)
    assert torch.equal(ours.objects.columns.layers, reference.columns.layers)
    assert (deepest > 0).all()  # every scene penetrates: the comparison is not vacuous
    torch.testing.assert_close(ours.deepest, deepest, rtol=1e-9, atol=0.0)
    scale = float(gradient.abs().max())
    torch.testing.assert_close(ours.gradient, gradient, rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize("objects", [2, 3, 4, 8])
def test_batched_repulsion_matches_the_torch_path(distance: Distance, objects: int) -> None:
    config = replace(VOXEL, distance=distance)
    scene = scenes(64, objects, seed=10 + objects)
    result = kernel(scene, config)
    assert_same_result(result, repulse(scene, config))
    assert (result.iterations > 0).float().mean() > 0.5


@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize("objects", [2, 3, 4, 8])
def test_single_scenes_match_the_torch_path(distance: Distance, objects: int) -> None:
    config = replace(VOXEL, distance=distance)
    for seed in (20, 21, 22):
        scene = scenes(1, objects, seed)
        assert_same_result(kernel(scene, config), repulse(scene, config))


@pytest.mark.parametrize(
    "config",
    [
        replace(VOXEL, voxel_size=0.01),
        replace(VOXEL, max_translation_step=None, max_rotation_step=None),
        replace(VOXEL, max_iterations=1),
        replace(VOXEL, max_iterations=0),
        replace(VOXEL, tolerance=0.0005, step_weight=50.0),
        replace(VOXEL, balance=0.4, distance="radial"),
    ],
    ids=["voxel-10mm", "no-caps", "one-step", "no-step", "strict", "balance"],
)
def test_every_setting_is_honoured(config: RepulsionConfig) -> None:
    scene = scenes(24, 4, seed=30)
    assert_same_result(kernel(scene, config), repulse(scene, config))


def test_balance_argument_is_clamped_as_repulse_clamps_it() -> None:
    scene = scenes(8, 3, seed=31)
    config = VOXEL
    for beta in (0.3, -0.5, 5.0):
        expected = repulse(scene, config, balance=torch.tensor(beta, dtype=F64))
        assert_same_result(kernel(scene, config, beta), expected)


def test_each_scene_stops_at_its_own_tolerance() -> None:
    scene = scenes(24, 4, seed=39)
    tolerance = torch.linspace(0.0005, 0.008, 24, dtype=F64)
    expected = repulse(scene, VOXEL, tolerance=tolerance)
    assert_same_result(kernel(scene, VOXEL, tolerance=tolerance), expected)
    assert len(set(expected.iterations.tolist())) > 2
    with pytest.raises(ValueError, match="tolerance"):
        repulse_upright(scene, VOXEL, 0.0, tolerance[:3])


def test_serial_and_parallel_variants_agree_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = scenes(40, 4, seed=32)
    config = VOXEL
    monkeypatch.setattr(repulsion_kernel, "PARALLEL_MIN_SCENES", 10**9)
    serial = kernel(scene, config)
    monkeypatch.setattr(repulsion_kernel, "PARALLEL_MIN_SCENES", 1)
    parallel = kernel(scene, config)
    for name in ("positions", "quaternions", "displacement", "iterations", "converged"):
        assert torch.equal(getattr(serial, name), getattr(parallel, name)), name


def test_upside_down_objects_count_as_upright_and_match() -> None:
    # A half-turn about x keeps the z-axis vertical (−e_z): upright_objects accepts it, and the
    # planar part of the rotation is then a reflection.
    scene = scenes(16, 4, seed=33)
    x1, y1, z1, w1 = scene.quaternions.unbind(-1)
    flipped = torch.stack((w1, z1, -y1, -x1), dim=-1)  # q ⊗ (1, 0, 0, 0)
    assert torch.allclose(
        quaternion_to_matrix(flipped)[..., :, 2],
        -quaternion_to_matrix(scene.quaternions)[..., :, 2],
    )
    pick = torch.rand(scene.mask.shape, generator=torch.Generator().manual_seed(0)) < 0.5
    scene = scene.with_poses(
        scene.positions, torch.where(pick[..., None], flipped, scene.quaternions)
    )
    config = VOXEL
    assert_same_result(kernel(scene, config), repulse(scene, config))


def kernel_or_none(scene: SceneBatch) -> RepulsionResult | None:
    return repulse_upright(scene, VOXEL, 0.0, torch.full((scene.num_scenes,), 0.005, dtype=F64))


def test_a_tilted_object_leaves_the_scene_to_the_torch_path() -> None:
    scene = scenes(3, 4, seed=34)
    half = 0.05  # a 0.1 rad tilt about x of the last scene's second object
    tilt = torch.tensor([math.sin(half), 0.0, 0.0, math.cos(half)], dtype=F64)
    quaternions = scene.quaternions.clone()
    quaternions[2, 1] = tilt
    tilted = scene.with_poses(scene.positions, quaternions)
    assert kernel_or_none(tilted) is None
    with pytest.raises(ValueError, match="upright"):
        evaluate_upright(tilted, 0.005)
    assert kernel_or_none(scene) is not None


def _assert_untouched(result: RepulsionResult, scene: SceneBatch, rows: slice) -> None:
    assert torch.equal(result.positions[rows], scene.positions[rows])
    assert torch.equal(result.quaternions[rows], scene.quaternions[rows])
    assert torch.equal(result.displacement[rows], torch.zeros_like(result.displacement[rows]))
    assert torch.equal(result.iterations[rows], torch.zeros_like(result.iterations[rows]))
    assert result.converged[rows].all()
    assert torch.equal(result.max_depth[rows], torch.zeros_like(result.max_depth[rows]))


def test_padding_and_scenes_without_pairs() -> None:
    none = SceneObjects(*(torch.zeros((0, k), dtype=F64) for k in (3, 2, 3, 4)))
    separated = scenes(4, 3, seed=35, penetrating=False)
    lonely = scenes(2, 1, seed=36)
    penetrating = scenes(4, 3, seed=37)
    batch = SceneBatch.cat(
        [separated, lonely, SceneBatch.from_list([none, none], 5, F64), penetrating.pad_to(5)]
    )
    assert batch.max_objects == 5
    config = VOXEL
    result = kernel(batch, config)
    _assert_untouched(result, batch, slice(0, 8))
    assert result.iterations[8:].sum() > 0
    # The padded penetrating scenes repulse exactly as without the padding.
    alone = kernel(penetrating, config)
    assert torch.equal(result.iterations[8:], alone.iterations)
    assert torch.equal(result.positions[8:, :3], alone.positions)
    assert torch.equal(result.displacement[8:, 3:], torch.zeros_like(result.displacement[8:, 3:]))
    # The torch path agrees on the scenes it can pack.
    assert_same_result(result, repulse(batch, config))
    # A batch without any object at all (which the torch path cannot pack).
    empty = SceneBatch.from_list([none, none, none], 2, F64)
    _assert_untouched(kernel(empty, config), empty, slice(None))


def test_float32_scenes_run_the_float64_loop_and_keep_their_dtype() -> None:
    scene = scenes(8, 4, seed=38).to(torch.float32)
    config = VOXEL
    result = kernel(scene, config)
    wide = kernel(scene.to(F64), config)
    assert result.positions.dtype == result.displacement.dtype == torch.float32
    assert result.max_depth.dtype == torch.float32
    assert torch.equal(result.iterations, wide.iterations)
    assert torch.equal(result.displacement, wide.displacement.to(torch.float32))
    # The torch float32 path, which rounds every step to float32, lands close by.
    torch.testing.assert_close(
        result.positions, repulse(scene, config).positions, rtol=0.0, atol=1e-4
    )
