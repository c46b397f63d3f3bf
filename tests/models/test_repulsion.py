"""The repulsion module: convergence, invariances, exactness where nothing penetrates, β."""

from __future__ import annotations

import math

import pytest
import torch

from sqpd.models.columns import potential_and_planar_gradient
from sqpd.models.configs import Distance
from sqpd.models.penetration import measure_penetration, penetration_potential
from sqpd.models.poses import quaternion_to_matrix, yaw_from_quaternion, yaw_quaternion_product
from sqpd.models.refinement import surface_depth
from sqpd.models.repulsion import Repulsion, RepulsionConfig, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.models.test_penetration import BOX, CYLINDER, scene_of

F64 = torch.float64


@pytest.fixture(scope="module")
def penetrating() -> SceneBatch:
    """200 random penetrating scenes of 2 to 8 objects."""
    return random_scenes(200, SceneSpec(min_objects=2, max_objects=8), seed=11)


def test_the_voxel_rule_separates_random_penetrating_scenes_within_the_cap(
    penetrating: SceneBatch,
) -> None:
    """The thesis's rule: the deepest voxel centre within 5 mm."""
    config = RepulsionConfig(stopping="voxel", tolerance=0.005)
    before = measure_penetration(penetrating, config.voxel_size)
    assert (before.scene_max_depth() > config.tolerance).float().mean() > 0.9
    result = repulse(penetrating, config)
    assert result.converged.float().mean() >= 0.99
    assert (result.iterations <= config.max_iterations).all()
    # The returned poses are the ones that were measured: remeasure them independently.
    after = measure_penetration(
        penetrating.with_poses(result.positions, result.quaternions), config.voxel_size
    )
    deepest = after.scene_max_depth()
    assert (deepest[result.converged] <= config.tolerance + 1e-6).all()
    assert torch.allclose(deepest, result.max_depth, atol=1e-6)
    ratio_before = before.scene_ratio(penetrating.mask).mean()
    ratio_after = after.scene_ratio(penetrating.mask).mean()
    assert ratio_after < 0.25 * ratio_before
    # Height and tilt are kept: only x, y and yaw change.
    assert torch.equal(result.positions[..., 2], penetrating.positions[..., 2])


def test_the_surface_rule_leaves_no_overlap_deeper_than_the_tolerance(
    penetrating: SceneBatch,
) -> None:
    """The default: the voxel loop, then separation on the surfaces to 1 mm."""
    config = RepulsionConfig()
    scenes = penetrating.select(slice(0, 8))
    result = repulse(scenes, config)
    assert bool(result.converged.all())
    assert (result.iterations <= config.max_iterations + config.refine_iterations).all()
    after = scenes.with_poses(result.positions, result.quaternions)
    assert torch.allclose(surface_depth(after), result.max_depth, atol=1e-6)
    assert float(result.max_depth.max()) <= config.tolerance
    # Checked independently of the samples, on 1 mm voxels.
    assert float(measure_penetration(after, 0.001).scene_max_depth().max()) <= 0.001 + 1e-6
    assert torch.equal(result.positions[..., 2], scenes.positions[..., 2])


def test_non_penetrating_scenes_are_returned_bit_identical() -> None:
    scene = random_scenes(16, SceneSpec(min_objects=2, max_objects=8, penetration=None), seed=2)
    result = repulse(scene)
    assert torch.equal(result.positions, scene.positions)
    assert torch.equal(result.quaternions, scene.quaternions)
    assert torch.equal(result.iterations, torch.zeros(16, dtype=torch.long))
    assert result.converged.all()
    assert torch.equal(result.displacement, torch.zeros_like(result.displacement))


def test_objects_that_penetrate_nothing_stay_exactly_where_they_were() -> None:
    scene = scene_of(
        [
            ((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.1),
            ((0.03, 0.03, 0.05), CYLINDER, (0.07, 0.01, 0.05), 0.0),
            ((0.04, 0.02, 0.04), BOX, (0.0, 0.3, 0.04), 0.4),  # far away
        ],
        dtype=torch.float32,
    )
    result = repulse(scene)
    assert result.iterations[0] > 0
    assert torch.equal(result.positions[0, 2], scene.positions[0, 2])
    assert torch.equal(result.quaternions[0, 2], scene.quaternions[0, 2])
    assert (result.displacement[0, :2, :2].norm(dim=-1) > 0).all()


def test_permuting_objects_permutes_the_result(penetrating: SceneBatch) -> None:
    # float64: object order changes summation order, which float32 rounding would amplify.
    scenes = penetrating.select(slice(0, 40)).to(torch.float64)
    permutation = torch.tensor([5, 2, 7, 0, 1, 6, 3, 4])
    direct = repulse(scenes)
    permuted = repulse(scenes.permute_objects(permutation))
    mask = scenes.mask[:, permutation]
    assert torch.equal(direct.iterations, permuted.iterations)
    assert torch.allclose(
        direct.positions[:, permutation][mask], permuted.positions[mask], atol=1e-9
    )
    assert torch.allclose(
        direct.quaternions[:, permutation][mask], permuted.quaternions[mask], atol=1e-9
    )


def test_rigid_planar_motion_of_the_scene_moves_the_result_the_same_way(
    penetrating: SceneBatch,
) -> None:
    scenes = penetrating.select(slice(0, 40))
    scenes = scenes.to(F64)
    angle, shift = 0.7, torch.tensor([0.3, -0.2, 0.0], dtype=F64)
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    turn = torch.tensor([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], dtype=F64)

    def move(positions: torch.Tensor, quaternions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x, y, z, w = quaternions.unbind(-1)
        tz, tw = turn[2], turn[3]
        turned = torch.stack(
            (tw * x - tz * y, tw * y + tz * x, tw * z + tz * w, tw * w - tz * z), -1
        )
        return positions @ rot.T + shift, turned

    direct = repulse(scenes)
    moved = repulse(scenes.with_poses(*move(scenes.positions, scenes.quaternions)))
    expected_positions, expected_quaternions = move(direct.positions, direct.quaternions)
    m = scenes.mask
    assert torch.equal(direct.iterations, moved.iterations)
    assert torch.allclose(moved.positions[m], expected_positions[m], atol=1e-9)
    assert torch.allclose(
        quaternion_to_matrix(moved.quaternions[m]),
        quaternion_to_matrix(expected_quaternions[m]),
        atol=1e-9,
    )


def test_padding_does_not_change_the_result(penetrating: SceneBatch) -> None:
    # In float64: the padded and the trimmed scene run the matrix products with other shapes,
    # which BLAS may block (and round) differently on other CPUs; in float32 an exact match
    # would be luck. In float64 that reordering stays near 1e-16, far below the 1e-12 bound.
    one = penetrating.select(slice(3, 4)).to(F64)
    count = int(one.mask.sum())
    trimmed = SceneBatch(
        one.sizes[:, :count],
        one.exponents[:, :count],
        one.positions[:, :count],
        one.quaternions[:, :count],
        one.mask[:, :count],
    )
    full, short = repulse(one), repulse(trimmed)
    assert count < one.max_objects  # the scene has padded slots
    assert int(short.iterations[0]) > 0  # and something to repulse
    assert torch.equal(full.iterations, short.iterations)
    torch.testing.assert_close(full.positions[:, :count], short.positions, atol=1e-12, rtol=0.0)
    torch.testing.assert_close(full.quaternions[:, :count], short.quaternions, atol=1e-12, rtol=0.0)


def test_iteration_cap_is_reported_as_not_converged() -> None:
    scene = random_scenes(
        8, SceneSpec(min_objects=4, max_objects=4, penetration=(0.02, 0.03)), seed=4
    )
    result = repulse(scene, RepulsionConfig(max_iterations=1, stopping="voxel", tolerance=0.005))
    assert (result.iterations <= 1).all()
    assert not result.converged.all()
    assert (result.max_depth[~result.converged] > 0.005).all()


def test_result_is_differentiable_in_balance() -> None:
    """gradcheck of the repulsed poses with respect to β through three unrolled steps."""
    scene = scene_of([
        ((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.1),
        ((0.03, 0.03, 0.05), CYLINDER, (0.075, 0.012, 0.05), 0.0),
    ])  # fmt: skip
    config = RepulsionConfig(
        voxel_size=0.01,
        stopping="voxel",
        tolerance=0.0,
        max_iterations=3,
        max_translation_step=None,
        max_rotation_step=None,
    )

    def poses(beta: torch.Tensor) -> torch.Tensor:
        result = repulse(scene, config, balance=beta, differentiable=True)
        return torch.cat(
            (result.positions[..., :2].flatten(), yaw_from_quaternion(result.quaternions).flatten())
        )

    beta = torch.tensor(0.3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(poses, (beta,), eps=1e-6, atol=1e-8)
    # And a loss on the result trains β through the module.
    module = Repulsion(config).train()
    loss = module(scene).positions[..., :2].square().sum()
    torch.autograd.backward(loss)
    assert module.balance.grad is not None
    assert module.balance.grad != 0


def test_bad_config_raises_naming_the_setting() -> None:
    for name, value in [
        ("voxel_size", 0.0),
        ("step_weight", -1.0),
        ("balance", 1.0),
        ("tolerance", -0.1),
        ("max_iterations", -1),
        ("max_translation_step", 0.0),
        ("distance", "euclid"),
        ("coarse_stride", 0),
        ("coarse_stride", 2.0),
    ]:
        with pytest.raises(ValueError, match=name):
            RepulsionConfig(**{name: value})  # type: ignore[arg-type]
    scene = scene_of([((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.0)])
    with pytest.raises(ValueError, match="balance"):
        repulse(scene, balance=torch.tensor(float("nan")))


def _tilted(scene: SceneBatch, angle: float, seed: int) -> SceneBatch:
    """``scene`` with about half its objects tilted by ``angle`` rad about a horizontal axis."""
    gen = torch.Generator().manual_seed(seed)
    b, n = scene.mask.shape
    heading = torch.rand((b, n), generator=gen, dtype=F64) * 2 * math.pi
    half = angle / 2
    tilt = torch.stack(
        (
            torch.cos(heading) * math.sin(half),
            torch.sin(heading) * math.sin(half),
            torch.zeros((b, n), dtype=F64),
            torch.full((b, n), math.cos(half), dtype=F64),
        ),
        dim=-1,
    ).to(scene.dtype)
    x1, y1, z1, w1 = scene.quaternions.unbind(-1)
    x2, y2, z2, w2 = tilt.unbind(-1)
    product = torch.stack(
        (
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ),
        dim=-1,
    )
    pick = torch.rand((b, n), generator=gen) < 0.5
    quaternions = torch.where(pick[..., None], product, scene.quaternions)
    return scene.with_poses(scene.positions, quaternions)


@pytest.mark.parametrize("distance", ["normalized", "radial"])
@pytest.mark.parametrize("tilt", [0.0, 0.3])
def test_analytic_planar_gradient_matches_autograd(distance: Distance, tilt: float) -> None:
    """The closed-form ∇V of the fast path against autograd of the dense potential (float64)."""
    scene = random_scenes(12, SceneSpec(min_objects=2, max_objects=6), seed=5, dtype=F64)
    if tilt:
        scene = _tilted(scene, tilt, seed=1)
    potential, gradient = potential_and_planar_gradient(scene, 0.005, distance)
    xy = torch.zeros((*scene.mask.shape, 2), dtype=F64, requires_grad=True)
    yaw = torch.zeros(scene.mask.shape, dtype=F64, requires_grad=True)
    moved = scene.with_poses(
        scene.positions + torch.nn.functional.pad(xy, (0, 1)),
        yaw_quaternion_product(yaw, scene.quaternions),
    )
    dense = penetration_potential(moved, 0.005, distance)
    grad_xy, grad_yaw = torch.autograd.grad(dense.sum(), (xy, yaw))
    expected = torch.cat((grad_xy, grad_yaw[..., None]), dim=-1)
    assert (dense > 0).all()
    assert torch.allclose(potential, dense.detach(), rtol=1e-12, atol=0)
    assert torch.allclose(gradient, expected, rtol=0, atol=1e-9 * float(expected.abs().max()))


@pytest.mark.parametrize("tilt", [0.0, 0.2])
def test_fast_path_matches_the_autograd_path(tilt: float) -> None:
    """differentiable=False (column culling, closed-form ∇V) against differentiable=True."""
    scene = random_scenes(10, SceneSpec(min_objects=2, max_objects=5), seed=8, dtype=F64)
    if tilt:
        scene = _tilted(scene, tilt, seed=2)
    config = RepulsionConfig(voxel_size=0.01, stopping="voxel")
    fast = repulse(scene, config)
    slow = repulse(scene, config, differentiable=True)
    assert torch.equal(fast.iterations, slow.iterations)
    assert torch.equal(fast.converged, slow.converged)
    assert torch.allclose(fast.positions, slow.positions.detach(), atol=1e-9, rtol=0)
    assert torch.allclose(fast.quaternions, slow.quaternions.detach(), atol=1e-9, rtol=0)
    assert torch.allclose(fast.max_depth, slow.max_depth.detach(), atol=1e-12, rtol=0)
