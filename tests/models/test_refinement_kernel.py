"""The compiled surface separation against the torch separation it replaces for upright scenes."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
import torch

from sqpd.models import refinement_kernel
from sqpd.models.configs import Distance
from sqpd.models.refinement import Separation

# The torch reference. Once refinement.separate tries separate_upright first, this must name its
# torch-only path instead.
from sqpd.models.refinement import separate as torch_separate
from sqpd.models.refinement_kernel import separate_upright
from sqpd.models.scene import SceneBatch, SceneObjects
from tests.models.kernel_cases import scenes

F64 = torch.float64
DISTANCES: tuple[Distance, ...] = ("normalized", "radial")


@pytest.fixture(autouse=True)
def serial_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test but the last runs the serial variant. After a parallel call numba's OpenMP
    workers spin for seconds (libgomp's default wait policy), which slows the torch reference
    many times over when other processes share the two cores; the last test runs the parallel
    variant and checks that it gives the serial one's results bit for bit."""
    monkeypatch.setattr(refinement_kernel, "PARALLEL_MIN_SCENES", 10**9)


def tolerances(batch: int, seed: int) -> torch.Tensor:
    """(B,) per-scene tolerances between 0.5 and 3 mm, in a seeded order."""
    order = torch.randperm(batch, generator=torch.Generator().manual_seed(seed))
    return torch.linspace(0.0005, 0.003, batch, dtype=F64)[order]


def kernel(scene: SceneBatch, tolerance: torch.Tensor, **settings: object) -> Separation:
    result = separate_upright(scene, tolerance, **settings)  # type: ignore[arg-type]
    assert result is not None
    return result


def assert_same_separation(ours: Separation, torch_path: Separation) -> None:
    """Equal iterations and outcome; offsets within 1e-9 m and rad, depths within 1e-12 m."""
    assert torch.equal(ours.iterations, torch_path.iterations)
    assert torch.equal(ours.separated, torch_path.separated)
    torch.testing.assert_close(ours.xy, torch_path.xy, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(ours.yaw, torch_path.yaw, rtol=0.0, atol=1e-9)
    torch.testing.assert_close(ours.depth, torch_path.depth, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(ours.initial_depth, torch_path.initial_depth, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize(
    ("objects", "batch", "seed"),
    [(2, 1, 1), (2, 16, 2), (3, 1, 3), (3, 16, 4), (4, 1, 5), (4, 16, 6), (8, 1, 7), (8, 3, 8)],
)
def test_separation_matches_the_torch_path(
    distance: Distance, objects: int, batch: int, seed: int
) -> None:
    scene = scenes(batch, objects, seed)
    tolerance = tolerances(batch, seed)
    ours = kernel(scene, tolerance, distance=distance)
    assert_same_separation(ours, torch_separate(scene, tolerance, distance=distance))
    assert bool((ours.iterations > 0).any())  # the comparison is not vacuous
    assert bool((ours.depth <= tolerance).eq(ours.separated).all())


@pytest.mark.parametrize(
    "settings",
    [
        {"iterations": 0},
        {"iterations": 1},
        {"max_translation_step": None, "max_rotation_step": None},
        {"max_translation_step": 0.001, "max_rotation_step": 0.01},
        {"balance": 0.4},
        {"balance": -0.3, "distance": "radial"},
        {"spacing": 0.003},
        {"coarse_stride": 1},
        {"coarse_stride": 3},
        {"coarse_stride": 3, "iterations": 1},
    ],
    ids=[
        "no-step",
        "one-step",
        "no-caps",
        "tight-caps",
        "balance",
        "balance-radial",
        "spacing",
        "every-sample",
        "stride-3",
        "stride-3-one-step",
    ],
)
def test_every_setting_is_honoured(settings: dict[str, object]) -> None:
    scene = scenes(6, 4, seed=20)
    tolerance = tolerances(6, seed=20)
    expected = torch_separate(scene, tolerance, **settings)  # type: ignore[arg-type]
    assert_same_separation(kernel(scene, tolerance, **settings), expected)


def test_bad_arguments_are_refused() -> None:
    scene = scenes(3, 2, seed=21)
    with pytest.raises(ValueError, match="tolerance"):
        separate_upright(scene, torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match="spacing"):
        separate_upright(scene, torch.zeros(3, dtype=F64), spacing=0.0)


def test_a_tilted_object_leaves_the_scene_to_the_torch_path() -> None:
    scene = scenes(3, 4, seed=22)
    half = 0.05  # a 0.1 rad tilt about x of the last scene's second object
    quaternions = scene.quaternions.clone()
    quaternions[2, 1] = torch.tensor([math.sin(half), 0.0, 0.0, math.cos(half)], dtype=F64)
    tolerance = torch.full((3,), 0.001, dtype=F64)
    assert separate_upright(scene.with_poses(scene.positions, quaternions), tolerance) is None
    assert separate_upright(scene, tolerance) is not None


def test_upside_down_objects_count_as_upright_and_match() -> None:
    scene = scenes(4, 3, seed=23)
    x, y, z, w = scene.quaternions.unbind(-1)
    flipped = torch.stack((w, z, -y, -x), dim=-1)  # q ⊗ (1, 0, 0, 0): the z-axis is −e_z
    pick = torch.rand(scene.mask.shape, generator=torch.Generator().manual_seed(0)) < 0.5
    scene = scene.with_poses(
        scene.positions, torch.where(pick[..., None], flipped, scene.quaternions)
    )
    tolerance = tolerances(4, seed=23)
    assert_same_separation(kernel(scene, tolerance), torch_separate(scene, tolerance))


def test_padding_and_scenes_without_pairs() -> None:
    none = SceneObjects(*(torch.zeros((0, k), dtype=F64) for k in (3, 2, 3, 4)))
    apart = scenes(3, 3, seed=24, penetrating=False)
    lonely = scenes(2, 1, seed=25)
    penetrating = scenes(3, 3, seed=26)
    batch = SceneBatch.cat(
        [apart, lonely, SceneBatch.from_list([none, none], 5, F64), penetrating.pad_to(5)]
    )
    assert batch.max_objects == 5
    tolerance = torch.full((10,), 0.001, dtype=F64)
    ours = kernel(batch, tolerance)
    assert_same_separation(ours, torch_separate(batch, tolerance))
    quiet = slice(0, 7)  # the scenes without a penetrating pair, and the empty ones
    assert int(ours.iterations[quiet].abs().sum()) == 0
    assert bool(ours.separated[quiet].all())
    assert float(ours.depth[quiet].abs().max()) == 0.0
    moved = slice(0, 3 * 3 + 2 * 1)  # their 11 packed objects
    assert float(ours.xy[moved].abs().max()) == 0.0
    assert float(ours.yaw[moved].abs().max()) == 0.0
    # The padded penetrating scenes separate exactly as without the padding.
    alone = kernel(penetrating, tolerance[7:])
    assert int(alone.iterations.min()) > 0
    assert torch.equal(ours.iterations[7:], alone.iterations)
    assert torch.equal(ours.xy[11:], alone.xy)
    assert torch.equal(ours.yaw[11:], alone.yaw)
    # A batch without any object at all.
    empty = SceneBatch.from_list([none, none, none], 2, F64)
    nothing = kernel(empty, torch.full((3,), 0.001, dtype=F64))
    assert nothing.xy.shape == (0, 2)
    assert nothing.yaw.shape == (0,)
    assert bool(nothing.separated.all())
    assert int(nothing.iterations.abs().sum()) == 0


def test_a_full_sample_library_starts_afresh(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = scenes(2, 4, seed=28)
    tolerance = tolerances(2, seed=28)
    expected = kernel(scene, tolerance)
    small = refinement_kernel._Library()
    small.LIMIT = 5  # fewer than the 8 shapes of the batch: it holds them for this call only
    monkeypatch.setattr(refinement_kernel, "_LIBRARY", small)
    for _ in range(2):
        ours = kernel(scene, tolerance)
        assert len(small.index) == 8
        for name in ("xy", "yaw", "iterations", "separated", "depth", "initial_depth"):
            assert torch.equal(getattr(ours, name), getattr(expected, name)), name


def test_objects_far_from_the_others_are_not_sampled(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = scenes(3, 4, seed=30)
    positions = scene.positions.clone()
    positions[:, 0, 0] += 1.0  # the first object of every scene a metre away from the rest
    scene = scene.with_poses(positions, scene.quaternions)
    tolerance = tolerances(3, seed=30)
    library = refinement_kernel._Library()
    monkeypatch.setattr(refinement_kernel, "_LIBRARY", library)
    ours = kernel(scene, tolerance)
    sizes, exponents = scene.sizes[:, 0].tolist(), scene.exponents[:, 0].tolist()
    far = {(*a, *e, 0.002) for a, e in zip(sizes, exponents, strict=True)}
    assert 0 < len(library.index) <= 3 * 3
    assert not far & set(library.index)  # the far objects' shapes were never sampled
    assert_same_separation(ours, torch_separate(scene, tolerance))
    assert bool((ours.iterations > 0).all())


def test_a_scene_that_needs_an_unsampled_object_runs_again_with_every_object_sampled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scene = scenes(4, 4, seed=31)
    tolerance = tolerances(4, seed=31)
    expected = torch_separate(scene, tolerance)
    library = refinement_kernel._Library()
    monkeypatch.setattr(refinement_kernel, "_LIBRARY", library)
    monkeypatch.setattr(refinement_kernel, "SAMPLE_REACH", -1.0)  # none sampled before the call
    ours = kernel(scene, tolerance)
    assert len(library.index) == 4 * 4  # sampled in the second run, all of them
    assert_same_separation(ours, expected)


def test_shapes_sampled_by_several_threads_are_those_sampled_by_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    if numba.get_num_threads() < 2:
        pytest.skip("needs two numba threads")
    scene = scenes(6, 4, seed=32)
    sizes = scene.sizes.reshape(-1, 3).numpy()
    exponents = scene.exponents.reshape(-1, 2).numpy()
    libraries = []
    for least in (10**9, 2):  # one thread, then two from 2 new shapes on
        monkeypatch.setattr(refinement_kernel, "PARALLEL_MIN_SHAPES", least)
        library = refinement_kernel._Library()
        samples = library.samples(sizes, exponents, 0.002, 6)
        libraries.append((library.index, samples))
    (index_one, one), (index_two, two) = libraries
    assert index_one == index_two
    assert len(index_one) == 24
    assert np.array_equal(one.shape_of, two.shape_of)
    for k in range(4):
        assert len(one[k]) == len(two[k]) == 24
        assert all(np.array_equal(a, b) for a, b in zip(one[k], two[k], strict=True))


def test_float32_scenes_run_the_float64_loop_and_keep_their_dtype() -> None:
    scene = scenes(4, 4, seed=29).to(torch.float32)
    tolerance = torch.full((4,), 0.001, dtype=torch.float32)
    ours = kernel(scene, tolerance)
    wide = kernel(scene.to(F64), tolerance.to(F64))
    assert ours.xy.dtype == ours.yaw.dtype == ours.depth.dtype == torch.float32
    assert torch.equal(ours.iterations, wide.iterations)
    assert torch.equal(ours.xy, wide.xy.to(torch.float32))
    # The torch float32 path, which rounds every step to float32, lands close by.
    torch.testing.assert_close(ours.xy, torch_separate(scene, tolerance).xy, rtol=0.0, atol=1e-4)


def test_serial_and_parallel_variants_agree_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    if numba.get_num_threads() < 2:
        pytest.skip("needs two numba threads")
    scene = scenes(12, 4, seed=27)
    tolerance = tolerances(12, seed=27)
    serial = kernel(scene, tolerance)  # serial: see serial_by_default
    monkeypatch.setattr(refinement_kernel, "PARALLEL_MIN_SCENES", 1)
    parallel = kernel(scene, tolerance)
    for name in ("xy", "yaw", "iterations", "separated", "depth", "initial_depth"):
        assert torch.equal(getattr(serial, name), getattr(parallel, name)), name
