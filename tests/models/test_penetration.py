"""Voxel penetration: exact mesh volumes, the potential's gradient, culling, input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from manifold3d import Manifold

from sqpd.models.geometry import sample_surface, surface_points
from sqpd.models.penetration import (
    FlatObjects,
    PairEntries,
    entry_depths,
    inside_entries,
    measure_penetration,
    penetration_potential,
)
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

F64 = torch.float64
BOX = (0.2, 0.2)
CYLINDER = (0.2, 1.0)


def yaw_quaternion(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def scene_of(
    objects: list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], float]],
    dtype: torch.dtype = F64,
) -> SceneBatch:
    """One scene from (size, exponents, position, yaw) tuples."""
    sizes = torch.tensor([[o[0] for o in objects]], dtype=dtype)
    exps = torch.tensor([[o[1] for o in objects]], dtype=dtype)
    pos = torch.tensor([[o[2] for o in objects]], dtype=dtype)
    quat = torch.tensor([[yaw_quaternion(o[3]) for o in objects]], dtype=dtype)
    return SceneBatch(sizes, exps, pos, quat, torch.ones((1, len(objects)), dtype=torch.bool))


def superquadric_mesh(
    size: tuple[float, ...], exps: tuple[float, ...], position: tuple[float, ...], yaw: float
) -> Manifold:
    """Convex hull of a dense sampling of the surface (superquadrics with e ≤ 2 are convex)."""
    a, e = torch.tensor(size, dtype=F64), torch.tensor(exps, dtype=F64)
    eta, omega = torch.meshgrid(
        torch.linspace(-math.pi / 2, math.pi / 2, 121, dtype=F64),
        torch.linspace(-math.pi, math.pi, 241, dtype=F64),
        indexing="ij",
    )
    grid = surface_points(a, e, eta.flatten(), omega.flatten())
    extra = sample_surface(a, e, 20000, torch.Generator().manual_seed(0))
    points = torch.cat((grid, extra)).numpy()
    c, s = math.cos(yaw), math.sin(yaw)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Manifold.hull_points(points @ rotation.T + np.asarray(position))


SMALL_BOX = ((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03))
PAIRS = [
    # box into box, 1 cm slab, aligned
    ((*SMALL_BOX, 0.0), ((0.04, 0.04, 0.05), BOX, (0.08, 0.01, 0.05), 0.0)),
    # box into box, rotated: a corner overlap
    ((*SMALL_BOX, 0.3), ((0.03, 0.06, 0.05), BOX, (0.07, 0.05, 0.05), -0.5)),
    # cylinder into box
    ((*SMALL_BOX, 0.2), ((0.03, 0.03, 0.06), CYLINDER, (0.07, 0.0, 0.06), 0.0)),
    # cylinder into cylinder
    (
        ((0.04, 0.04, 0.05), CYLINDER, (0.0, 0.0, 0.05), 0.0),
        ((0.03, 0.03, 0.04), CYLINDER, (0.06, 0.01, 0.04), 1.0),
    ),
]


@pytest.mark.parametrize("pair", PAIRS)
def test_voxel_ratio_matches_exact_mesh_intersection(pair: tuple) -> None:  # type: ignore[type-arg]
    """Voxel penetration ratio vs manifold3d's exact intersection volume of the same shapes.

    Tolerance: a voxel is misclassified only if its centre lies within √3/2·d of the
    intersection's boundary, so |error| ≤ √3/2 · d · area(i ∩ j) / volume(i).
    """
    d = 0.002
    scene = scene_of(list(pair))
    report = measure_penetration(scene, d)
    meshes = [superquadric_mesh(*obj) for obj in pair]
    overlap = meshes[0] ^ meshes[1]
    assert overlap.volume() > 0
    for k in range(2):
        exact = overlap.volume() / meshes[k].volume()
        bound = math.sqrt(3) / 2 * d * overlap.surface_area() / meshes[k].volume()
        assert abs(float(report.ratio[0, k]) - exact) <= bound, (
            k,
            float(report.ratio[0, k]),
            exact,
        )


def test_separated_objects_do_not_penetrate() -> None:
    scene = random_scenes(8, SceneSpec(min_objects=2, max_objects=6, penetration=None), seed=3)
    report = measure_penetration(scene, 0.002)
    assert torch.equal(report.ratio, torch.zeros_like(report.ratio))
    assert torch.equal(report.max_depth, torch.zeros_like(report.max_depth))
    assert torch.equal(penetration_potential(scene, 0.005), torch.zeros(8))


def test_potential_gradient_matches_finite_differences() -> None:
    """gradcheck of V with respect to every object's position and quaternion (float64)."""
    base = scene_of([
        ((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.1),
        ((0.03, 0.03, 0.05), CYLINDER, (0.072, 0.01, 0.05), 0.0),
        ((0.04, 0.02, 0.04), BOX, (0.0, 0.055, 0.04), 0.4),
    ])  # fmt: skip

    def potential(positions: torch.Tensor, quaternions: torch.Tensor) -> torch.Tensor:
        return penetration_potential(base.with_poses(positions, quaternions), 0.01)

    positions = base.positions.clone().requires_grad_()
    quaternions = base.quaternions.clone().requires_grad_()
    assert float(potential(positions, quaternions).detach()) > 0
    assert torch.autograd.gradcheck(potential, (positions, quaternions), eps=1e-7, atol=1e-9)


def test_culled_evaluation_equals_dense_potential() -> None:
    scene = random_scenes(20, SceneSpec(min_objects=2, max_objects=8), seed=5, dtype=F64)
    dense = penetration_potential(scene, 0.005)
    objects = FlatObjects.from_scene(scene, 0.005)
    rotations = quaternion_to_matrix(scene.quaternions[objects.scene, objects.slot])
    positions = scene.positions[objects.scene, objects.slot]
    entries = PairEntries.expand(objects, objects.candidate_pairs(positions), rotations, positions)
    entries = entries.select(inside_entries(objects, entries, rotations, positions))
    depth = entry_depths(objects, entries, rotations, positions)
    culled = torch.zeros(20, dtype=F64).index_add(
        0, objects.scene[entries.voxel_penetrator], depth * 0.005**3
    )
    assert (dense > 0).all()
    assert torch.allclose(dense, culled, rtol=1e-12, atol=0)


def test_scene_batch_rejects_bad_input_naming_the_field() -> None:
    good = scene_of([((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.0)])

    def with_(**changes: torch.Tensor) -> SceneBatch:
        fields = {
            "sizes": good.sizes,
            "exponents": good.exponents,
            "positions": good.positions,
            "quaternions": good.quaternions,
            "mask": good.mask,
        } | changes
        return SceneBatch(**fields)

    cases = {
        "sizes": good.sizes * -1,
        "exponents": torch.full_like(good.exponents, 2.5),
        "positions": torch.full_like(good.positions, float("nan")),
        "quaternions": torch.full_like(good.quaternions, float("inf")),
    }
    for name, value in cases.items():
        with pytest.raises(ValueError, match=name):
            with_(**{name: value})
    with pytest.raises(ValueError, match="positions"):
        with_(positions=torch.zeros(1, 1, 2, dtype=F64))
    with pytest.raises(ValueError, match="mask"):
        with_(mask=torch.ones(1, 1))
    with pytest.raises(ValueError, match="quaternions"):
        with_(quaternions=torch.zeros(1, 1, 4, dtype=F64))
    # Padding may hold anything: a NaN behind the mask is ignored.
    padded = SceneBatch(
        torch.cat((good.sizes, torch.full_like(good.sizes, float("nan"))), 1),
        torch.cat((good.exponents, good.exponents), 1),
        torch.cat((good.positions, good.positions), 1),
        torch.cat((good.quaternions, good.quaternions), 1),
        torch.tensor([[True, False]]),
    )
    assert padded.num_scenes == 1


def test_derived_batches_check_their_shapes_and_new_poses() -> None:
    """select, cat, pad_to and permute_objects reuse checked values (shape checks only);
    with_poses checks the new poses: a NaN position or a zero quaternion is still refused."""
    good = scene_of(
        [
            ((0.05, 0.04, 0.03), BOX, (0.0, 0.0, 0.03), 0.0),
            ((0.02, 0.02, 0.03), BOX, (0.1, 0.0, 0.03), 0.3),
        ]
    )
    both = SceneBatch.cat([good, good.pad_to(3)])
    assert both.max_objects == 3
    assert both.num_scenes == 2
    assert torch.equal(both.select(slice(1, 2)).positions[:, :2], good.positions)
    assert torch.equal(good.permute_objects(torch.tensor([1, 0])).sizes[0, 0], good.sizes[0, 1])
    with pytest.raises(ValueError, match="positions"):
        good.with_poses(torch.full_like(good.positions, float("nan")), good.quaternions)
    with pytest.raises(ValueError, match="quaternions"):
        good.with_poses(good.positions, torch.zeros_like(good.quaternions))
    with pytest.raises(ValueError, match="positions must have shape"):
        good.with_poses(good.positions[..., :2], good.quaternions)
    with pytest.raises(ValueError, match="share one float"):
        good.with_poses(good.positions.float(), good.quaternions)
    moved = good.with_poses(good.positions + 0.01, good.quaternions)
    assert torch.equal(moved.sizes, good.sizes)
