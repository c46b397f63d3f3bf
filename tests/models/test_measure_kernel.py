"""The compiled penetration measurement against the torch one it replaces for upright scenes."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
import torch
from numpy.typing import NDArray

from sqpd.models import measure_kernel
from sqpd.models.configs import Distance
from sqpd.models.depth_kernel import _jit
from sqpd.models.geometry import voxel_columns, voxelize_batch
from sqpd.models.measure_kernel import measure_counts, measure_upright
from sqpd.models.penetration import (
    FlatObjects,
    PairEntries,
    PenetrationReport,
    _flat_poses,
    entry_depths,
    inside_entries,
    measure_penetration,
)
from sqpd.models.repulsion_kernel import _Objects, _pack, evaluate_upright, lay_out
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.scene_builder import BOX_EXPONENTS, SceneSpec, random_scenes

F64 = torch.float64
DISTANCES: tuple[Distance, ...] = ("normalized", "radial")
VOXEL_SIZES = (0.005, 0.002)
OBJECT_COUNTS = (2, 3, 4, 8)


@cache
def scenes(batch: int, objects: int, seed: int, penetrating: bool = True) -> SceneBatch:
    """``batch`` float64 scenes of exactly ``objects`` objects (penetrating 2–20 mm as placed,
    or separated by 5–30 mm)."""
    spec = SceneSpec(
        min_objects=objects,
        max_objects=objects,
        penetration=(0.002, 0.02) if penetrating else None,
    )
    return random_scenes(batch, spec, seed, dtype=F64)


def kernel(scene: SceneBatch, voxel_size: float, distance: Distance) -> PenetrationReport:
    report = measure_upright(scene, voxel_size, distance)
    assert report is not None
    return report


def assert_same_report(ours: PenetrationReport, reference: PenetrationReport) -> None:
    """The same ratios (counts over counts: exact) and depths within 1e-12 m."""
    assert ours.ratio.dtype == reference.ratio.dtype
    assert ours.max_depth.dtype == reference.max_depth.dtype
    torch.testing.assert_close(ours.ratio, reference.ratio, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(ours.max_depth, reference.max_depth, rtol=0.0, atol=1e-12)


def reference(
    scene: SceneBatch, voxel_size: float
) -> tuple[dict[Distance, PenetrationReport], torch.Tensor]:
    """:func:`measure_penetration` of both distances (its body, with the voxels, pairs and
    inside entries, the costly part and the same for both, found once), and the (B, N) voxel
    counts (``VoxelGrid.voxel_counts()``, 0 for padding)."""
    with torch.no_grad():
        objects = FlatObjects.from_scene(scene, voxel_size)
        rotations, positions = _flat_poses(scene, objects)
        pairs = objects.candidate_pairs(positions)
        entries = PairEntries.expand(objects, pairs, rotations, positions)
        entries = entries.select(inside_entries(objects, entries, rotations, positions))
        hit = torch.zeros(objects.grid.points.shape[0], dtype=torch.bool)
        hit[entries.voxel] = True
        hits = torch.zeros(objects.sizes.shape[0], dtype=positions.dtype).index_add(
            0, objects.grid.owner, hit.to(positions.dtype)
        )
        ratio = scene.sizes.new_zeros(scene.mask.shape)
        ratio[objects.scene, objects.slot] = hits / objects.voxel_count
        reports = {}
        for distance in DISTANCES:
            depth = entry_depths(objects, entries, rotations, positions, distance)
            deepest = positions.new_zeros(objects.sizes.shape[0])
            deepest = deepest.scatter_reduce(0, entries.voxel_penetrator, depth, reduce="amax")
            deepest = deepest.scatter_reduce(0, entries.voxel_penetrated, depth, reduce="amax")
            max_depth = scene.sizes.new_zeros(scene.mask.shape)
            max_depth[objects.scene, objects.slot] = deepest
            reports[distance] = PenetrationReport(ratio=ratio, max_depth=max_depth)
        voxels = torch.zeros(scene.mask.shape, dtype=torch.long)
        voxels[objects.scene, objects.slot] = objects.grid.voxel_counts()
        return reports, voxels


def assert_matches_reference(scene: SceneBatch, voxel_size: float) -> PenetrationReport:
    """Both distances against :func:`reference`, and the ratio's denominators; returns the
    reference's normalised report."""
    expected, voxels = reference(scene, voxel_size)
    for distance in DISTANCES:
        assert_same_report(kernel(scene, voxel_size, distance), expected[distance])
    counts = measure_counts(scene, voxel_size)
    assert counts is not None
    assert torch.equal(counts.voxels, voxels)
    return expected["normalized"]


def tilted(scene: SceneBatch) -> SceneBatch:
    """``scene`` with its first object of every scene tilted by 0.1 rad about x."""
    half = 0.05
    quaternions = scene.quaternions.clone()
    quaternions[:, 0] = torch.tensor([math.sin(half), 0.0, 0.0, math.cos(half)], dtype=F64)
    return scene.with_poses(scene.positions, quaternions)


def test_the_reference_is_measure_penetration() -> None:
    # Bit for bit where measure_penetration takes the torch path (a tilted object; once it
    # tries measure_upright first, the only such scenes), the same figures on upright scenes.
    upright = SceneBatch.cat([scenes(8, 3, seed=39), scenes(4, 4, seed=38)])
    for scene in (tilted(upright), upright):
        for distance, report in reference(scene, 0.005)[0].items():
            expected = measure_penetration(scene, 0.005, distance)
            if scene is upright:
                assert_same_report(report, expected)
            else:
                assert torch.equal(report.ratio, expected.ratio)
                assert torch.equal(report.max_depth, expected.max_depth)


@pytest.mark.parametrize("voxel_size", VOXEL_SIZES)
@pytest.mark.parametrize("objects", OBJECT_COUNTS)
def test_batches_match_measure_penetration(voxel_size: float, objects: int) -> None:
    scene = scenes(32, objects, seed=40 + objects)
    expected = assert_matches_reference(scene, voxel_size)
    assert (expected.ratio[:, 0] > 0).float().mean() > 0.5  # not vacuous


@pytest.mark.parametrize(
    ("voxel_size", "objects"), [(0.005, 2), (0.005, 3), (0.005, 4), (0.005, 8), (0.002, 4)]
)
def test_separated_batches_match_measure_penetration(voxel_size: float, objects: int) -> None:
    scene = scenes(32, objects, seed=50 + objects, penetrating=False)
    assert_matches_reference(scene, voxel_size)
    assert not kernel(scene, voxel_size, "normalized").ratio.any()


@pytest.mark.parametrize("voxel_size", VOXEL_SIZES)
@pytest.mark.parametrize("objects", OBJECT_COUNTS)
def test_single_scenes_match_measure_penetration(voxel_size: float, objects: int) -> None:
    assert_matches_reference(scenes(1, objects, seed=60 + objects), voxel_size)
    assert_matches_reference(scenes(1, objects, seed=70 + objects, penetrating=False), voxel_size)


def general_scenes(batch: int, slots: int, seed: int) -> SceneBatch:
    """Crowded upright scenes of any superquadrics (sizes 4–64 mm, exponents 0.1–2), a third
    of them upside down (z-axis −e_z), some slots padding."""
    g = torch.Generator().manual_seed(seed)

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(shape, generator=g, dtype=F64)

    sizes = 0.004 + 0.06 * uniform(batch, slots, 3)
    exponents = 0.1 + 1.9 * uniform(batch, slots, 2)
    positions = 0.08 * (uniform(batch, slots, 3) - 0.5)
    half_yaw = math.pi * (uniform(batch, slots) - 0.5)
    zero = torch.zeros_like(half_yaw)
    upright = torch.stack((zero, zero, torch.sin(half_yaw), torch.cos(half_yaw)), dim=-1)
    flipped = torch.stack((torch.cos(half_yaw), torch.sin(half_yaw), zero, zero), dim=-1)
    flip = uniform(batch, slots) < 1 / 3
    quaternions = torch.where(flip[..., None], flipped, upright)
    mask = uniform(batch, slots) < 0.85
    return SceneBatch(sizes, exponents, positions, quaternions, mask)


@pytest.mark.parametrize("voxel_size", [0.005, 0.003])
def test_any_upright_superquadrics_match(voxel_size: float) -> None:
    scene = general_scenes(24, 5, seed=int(1000 * voxel_size))
    expected = assert_matches_reference(scene, voxel_size)
    assert float(expected.ratio.mean()) > 0.1  # heavily overlapping


def box(size: float, x: float) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    return (size, size, size), BOX_EXPONENTS, x


def scene_of(objects: list[tuple[tuple[float, ...], tuple[float, ...], float]]) -> SceneBatch:
    """One scene of upright, unrotated objects (size, exponents, x) on the x-axis."""
    k = len(objects)
    sizes = torch.tensor([[o[0] for o in objects]], dtype=F64)
    exponents = torch.tensor([[o[1] for o in objects]], dtype=F64)
    positions = torch.tensor([[(o[2], 0.0, 0.0) for o in objects]], dtype=F64)
    quaternions = torch.tensor([[(0.0, 0.0, 0.0, 1.0)] * k], dtype=F64)
    mask = torch.ones((1, k), dtype=torch.bool)
    return SceneBatch(sizes, exponents, positions, quaternions, mask)


def test_a_voxel_inside_two_objects_counts_once() -> None:
    # A large box, and two copies of a small one straddling its face: each voxel of the large
    # box inside the small ones is inside both copies.
    one = scene_of([box(0.05, 0.0), box(0.02, 0.053)])
    two = scene_of([box(0.05, 0.0), box(0.02, 0.053), box(0.02, 0.053)])
    ratio_one = kernel(one, 0.002, "normalized").ratio
    ours = kernel(two, 0.002, "normalized")
    assert_same_report(ours, reference(two, 0.002)[0]["normalized"])
    assert 0 < float(ratio_one[0, 0]) < 0.1
    assert float(ours.ratio[0, 0]) == float(ratio_one[0, 0])  # not twice as much
    assert torch.equal(ours.ratio[0, 1:], torch.ones(2, dtype=F64))  # each inside its twin


def test_thin_objects_keep_their_rescued_voxels() -> None:
    # Thinner than a voxel: geometry keeps the voxels at z = ±d/2 of the columns inside.
    thin = ((0.03, 0.02, 0.0015), (0.5, 1.0), 0.005)
    scene = scene_of([box(0.04, 0.0), thin, ((0.0015, 0.0015, 0.0015), (1.0, 1.0), -0.01)])
    for voxel_size in (0.005, 0.002):
        assert_matches_reference(scene, voxel_size)
        assert torch.equal(kernel(scene, 0.005, "radial").ratio[0, 1:], torch.ones(2, dtype=F64))


def test_a_tilted_object_leaves_the_scene_to_the_torch_path() -> None:
    scene = scenes(3, 4, seed=70)
    assert measure_upright(tilted(scene.select(slice(2, 3))), 0.005) is None
    one_tilted = SceneBatch.cat([scene.select(slice(0, 2)), tilted(scene.select(slice(2, 3)))])
    assert measure_upright(one_tilted, 0.005) is None
    assert measure_upright(scene, 0.005) is not None


def test_padding_and_scenes_without_objects() -> None:
    none = SceneObjects(*(torch.zeros((0, k), dtype=F64) for k in (3, 2, 3, 4)))
    separated = scenes(4, 3, seed=71, penetrating=False)
    lonely = scenes(2, 1, seed=72)
    penetrating = scenes(4, 3, seed=73)
    batch = SceneBatch.cat(
        [separated, lonely, SceneBatch.from_list([none, none], 5, F64), penetrating.pad_to(5)]
    )
    ours = kernel(batch, 0.005, "normalized")
    assert ours.ratio.shape == ours.max_depth.shape == (12, 5)
    assert not ours.ratio[:8].any()
    assert not ours.max_depth[:8].any()
    assert not ours.ratio[:, 3:].any()
    assert_same_report(ours, reference(batch, 0.005)[0]["normalized"])
    # The padded scenes measure exactly as without the padding.
    alone = kernel(penetrating, 0.005, "normalized")
    assert torch.equal(ours.ratio[8:, :3], alone.ratio)
    assert torch.equal(ours.max_depth[8:, :3], alone.max_depth)
    # A batch without any object at all (which the torch path cannot flatten).
    empty = measure_upright(SceneBatch.from_list([none, none, none], 2, F64), 0.005)
    assert empty is not None
    assert torch.equal(empty.ratio, torch.zeros((3, 2), dtype=F64))
    assert torch.equal(empty.max_depth, torch.zeros((3, 2), dtype=F64))


def test_serial_and_parallel_variants_agree_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = scenes(40, 4, seed=74)
    for distance in DISTANCES:
        monkeypatch.setattr(measure_kernel, "PARALLEL_MIN_SCENES", 10**9)
        serial = measure_counts(scene, 0.002, distance)
        monkeypatch.setattr(measure_kernel, "PARALLEL_MIN_SCENES", 1)
        parallel = measure_counts(scene, 0.002, distance)
        assert serial is not None
        assert parallel is not None
        for name in ("inside", "voxels", "max_depth"):
            assert torch.equal(getattr(serial, name), getattr(parallel, name)), name
        # The two compiled variants themselves (the parallel one whatever the thread count).
        outputs = []
        for variant in (measure_kernel._measure_serial, measure_kernel._measure_parallel):
            packed = _pack(scene, 0.002)
            assert packed is not None
            m = packed.scene.shape[0]
            out = (np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64), np.zeros(m))
            source = measure_kernel.first_of_shape(packed.objects.sizes, packed.objects.exponents)
            variant(packed.objects, 0.002, distance == "normalized", *out, source)
            outputs.append(out)
        for a, b in zip(*outputs, strict=True):
            assert np.array_equal(a, b)


def test_float32_scenes_are_measured_in_float64_and_keep_their_dtype() -> None:
    scene = scenes(8, 4, seed=75).to(torch.float32)
    ours = kernel(scene, 0.002, "normalized")
    wide = measure_counts(scene.to(F64), 0.002)
    assert wide is not None
    assert ours.ratio.dtype == ours.max_depth.dtype == torch.float32
    assert torch.equal(ours.ratio, wide.inside.to(torch.float32) / wide.voxels.clamp_min(1))
    assert torch.equal(ours.max_depth, wide.max_depth.to(torch.float32))
    # The torch float32 path rounds every voxel centre to float32: a few boundary voxels differ.
    expected = reference(scene, 0.002)[0]["normalized"]
    torch.testing.assert_close(ours.ratio, expected.ratio, rtol=0.0, atol=1e-3)
    torch.testing.assert_close(ours.max_depth, expected.max_depth, rtol=0.0, atol=1e-6)


@pytest.mark.parametrize("distance", DISTANCES)
def test_depths_are_the_repulsion_kernels_bit_for_bit(distance: Distance) -> None:
    # The repulsion kernel evaluates every voxel inside (no depth bound): its deepest voxel of
    # each scene is the deepest object's max_depth, in the same arithmetic.
    scene = scenes(16, 4, seed=76)
    ours = kernel(scene, 0.005, distance)
    assert torch.equal(evaluate_upright(scene, 0.005, distance).deepest, ours.max_depth.amax(-1))


@_jit()
def _layouts(objects: _Objects, d: float, voxels: NDArray[np.int64]) -> None:
    for m in range(objects.sizes.shape[0]):
        voxels[m] = lay_out(m, objects, d)


def test_column_layout_is_geometrys() -> None:
    g = torch.Generator().manual_seed(77)
    m = 600
    sizes = 0.0005 + 0.08 * torch.rand((1, m, 3), generator=g, dtype=F64)
    sizes[0, :150] *= 0.03  # thinner than a voxel: the rescue
    exponents = 0.1 + 1.9 * torch.rand((1, m, 2), generator=g, dtype=F64)
    zeros = torch.zeros((1, m, 3), dtype=F64)
    identity = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(1, m, 4)
    scene = SceneBatch(sizes, exponents, zeros, identity, torch.ones((1, m), dtype=torch.bool))
    for d in (0.005, 0.002):
        ours = _pack(scene, d)
        assert ours is not None
        voxels = np.zeros(m, dtype=np.int64)
        _layouts(ours.objects, d, voxels)
        columns = voxel_columns(sizes[0], exponents[0], d)
        assert np.array_equal(ours.objects.layers, columns.layers.numpy())
        grid = voxelize_batch(sizes[0], exponents[0], d)
        assert np.array_equal(voxels, grid.voxel_counts().numpy())


def test_bad_voxel_size_is_rejected() -> None:
    with pytest.raises(ValueError, match="voxel_size"):
        measure_upright(scenes(1, 2, seed=78), 0.0)


def test_objects_of_one_shape_share_a_layout_and_measure_as_if_laid_out_alone() -> None:
    # The scenes a request measures share their shapes (before and after its push): the
    # layout is made once per shape and copied; the figures are each scene's own.
    base = scenes(6, 4, seed=79)
    moved = SceneBatch(base.sizes, base.exponents, base.positions.flip(1), base.quaternions,
                       base.mask)  # fmt: skip
    both = SceneBatch.cat([base, moved])
    packed = _pack(both, 0.002)
    assert packed is not None
    source = measure_kernel.first_of_shape(packed.objects.sizes, packed.objects.exponents)
    m = source.shape[0]
    assert (source[m // 2 :] == source[: m // 2]).all()  # the second half copies the first
    assert (source[: m // 2] == np.arange(m // 2)).all()
    together = measure_counts(both, 0.002)
    alone = [measure_counts(s, 0.002) for s in (base, moved)]
    assert together is not None
    for name in ("inside", "voxels", "max_depth"):
        parts = [getattr(a, name) for a in alone if a is not None]
        assert torch.equal(getattr(together, name), torch.cat(parts)), name
