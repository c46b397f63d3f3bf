"""Separation on the surfaces (models/refinement.py): samples on the superquadric, the check, and
the Gauss–Newton steps that leave no overlap deeper than the tolerance."""

from __future__ import annotations

import pytest
import torch

from sqpd.models.geometry import log_implicit_function
from sqpd.models.penetration import measure_penetration
from sqpd.models.poses import yaw_quaternion_product
from sqpd.models.refinement import _face_patches, separate, surface_depth, surface_samples
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

F64 = torch.float64


def _moved(scene: SceneBatch, xy: torch.Tensor, yaw: torch.Tensor) -> SceneBatch:
    s, k, _ = scene.packed_index()
    positions, quaternions = scene.positions.clone(), scene.quaternions.clone()
    positions[s, k, :2] += xy
    quaternions[s, k] = yaw_quaternion_product(yaw, quaternions[s, k])
    return scene.with_poses(positions, quaternions)


def test_samples_lie_on_the_surface_and_reach_its_extremes() -> None:
    sizes = torch.tensor([[0.03, 0.02, 0.05], [0.025, 0.025, 0.04]], dtype=F64)
    exponents = torch.tensor([[0.2, 0.2], [0.2, 1.0]], dtype=F64)
    samples = surface_samples(sizes, exponents, 0.002)
    for m in range(2):
        first = int(samples.patch_start[samples.start[m]])
        last = int(samples.patch_start[samples.start[m] + samples.count[m] - 1])
        last += int(samples.patch_count[samples.start[m] + samples.count[m] - 1])
        points = samples.points[first:last]
        log_f = log_implicit_function(
            points, sizes[m].expand_as(points), exponents[m].expand(len(points), 2)
        )
        assert log_f.abs().max() < 1e-9
        # The flat faces are sampled out to their extremes along each axis.
        assert torch.allclose(points.abs().amax(0), sizes[m], atol=1e-12)
    # Patches cover every sample once, in order.
    assert int(samples.patch_count.sum()) == len(samples.points)
    assert torch.equal(samples.patch_start[1:], torch.cumsum(samples.patch_count, 0)[:-1])


def test_the_coarse_samples_hold_every_corner() -> None:
    sizes = torch.tensor([[0.03, 0.02, 0.05]], dtype=F64)
    exponents = torch.tensor([[0.2, 0.2]], dtype=F64)
    assert bool(surface_samples(sizes, exponents, 0.002, coarse_stride=1).coarse.all())
    samples = surface_samples(sizes, exponents, 0.002, coarse_stride=2)
    share = float(samples.coarse.double().mean())
    assert 0.25 <= share < 0.3, share  # a quarter, and the last rows and columns
    # On the box's grid (before the projection onto the surface) every corner (three
    # coordinates at their extremes) is coarse; the samples are those points, projected.
    grid, _, coarse = _face_patches(sizes[0], 0.002, 2)
    assert torch.equal(coarse, samples.coarse)
    corner = (grid.abs() >= sizes[0] - 1e-12).all(-1)
    assert int(corner.sum()) == 8 * 3  # each corner on its three faces
    assert bool(coarse[corner].all())
    with pytest.raises(ValueError, match="coarse_stride"):
        surface_samples(sizes, exponents, 0.002, coarse_stride=0)


@pytest.mark.parametrize("coarse_stride", [1, 2])
@pytest.mark.parametrize("objects", [2, 4])
def test_separate_leaves_no_overlap_deeper_than_the_tolerance(
    objects: int, coarse_stride: int
) -> None:
    scene = random_scenes(6, SceneSpec(min_objects=objects, max_objects=objects,
                                        penetration=(0.002, 0.012)), 3, dtype=F64)  # fmt: skip
    before = measure_penetration(scene, 0.001).scene_max_depth()
    assert bool((before > 0.002).all()), "every scene starts penetrating"
    tolerance = torch.full((6,), 0.001, dtype=F64)
    result = separate(scene, tolerance, iterations=40, coarse_stride=coarse_stride)
    assert bool(result.separated.all()), result.depth
    after = _moved(scene, result.xy, result.yaw)
    # Checked independently of the samples: 1 mm voxels, and samples twice as dense.
    assert float(measure_penetration(after, 0.001).scene_max_depth().max()) <= 0.001
    assert float(surface_depth(after, spacing=0.001).max()) <= 0.001 + 1e-6
    assert torch.allclose(result.depth, surface_depth(after), atol=1e-12)


def test_separated_scenes_do_not_move_and_each_scene_has_its_tolerance() -> None:
    apart = random_scenes(
        3, SceneSpec(min_objects=3, max_objects=3, penetration=None), 1, dtype=F64
    )
    result = separate(apart, torch.full((3,), 0.001, dtype=F64))
    assert int(result.iterations.sum()) == 0
    assert bool((result.xy == 0).all() & (result.yaw == 0).all())
    into = random_scenes(2, SceneSpec(min_objects=2, max_objects=2, penetration=(0.006, 0.008)),
                         2, dtype=F64)  # fmt: skip
    loose = torch.tensor([0.001, 0.02], dtype=F64)
    result = separate(into, loose)
    assert int(result.iterations[0]) > 0
    assert int(result.iterations[1]) == 0  # already within its 2 cm tolerance
    assert float(result.xy.reshape(2, 2, 2)[1].abs().max()) == 0.0
