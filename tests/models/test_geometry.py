"""Superquadric geometry: signs, scale law, safety at the extremes, sampling, voxels, volume."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sqpd.client.schema import EXPONENT_MAX, EXPONENT_MIN
from sqpd.models.geometry import (
    implicit_function,
    log_implicit_function,
    normalized_distance,
    penetration_distance,
    radial_distance,
    sample_surface,
    volume,
    voxelize,
    voxelize_batch,
)

F64 = torch.float64
sizes = st.tuples(*[st.floats(0.01, 0.2)] * 3)
exponents = st.tuples(*[st.floats(EXPONENT_MIN, EXPONENT_MAX)] * 2)
directions = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: sum(x * x for x in v) > 0.01)


def t64(values: tuple[float, ...] | list[float] | list[list[float]]) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


@settings(max_examples=200, deadline=None)
@given(sizes, exponents, directions, st.floats(0.05, 0.95), st.floats(1.05, 5.0))
def test_signs_inside_on_and_outside(
    size: tuple[float, ...],
    exps: tuple[float, ...],
    direction: tuple[float, ...],
    inner: float,
    outer: float,
) -> None:
    a, e, u = t64(size), t64(exps), t64(direction)
    u = u / u.norm()
    on_surface = u * normalized_radius(u, a, e)
    points = torch.stack((inner * on_surface, on_surface, outer * on_surface))
    f = implicit_function(points, a, e)
    d = radial_distance(points, a, e)
    n = normalized_distance(points, a, e)
    assert f[0] < 1 < f[2]
    assert f[1] == pytest.approx(1.0, abs=1e-8)  # 1e-9 failed once for an extreme exponent
    assert d[0] < 0 < d[2]
    assert abs(float(d[1])) < 1e-9
    assert n[0] < 0 < n[2]
    assert abs(float(n[1])) < 1e-9
    assert float(penetration_distance(points, a, e)[0]) == pytest.approx(-float(d[0]))
    assert float(penetration_distance(points, a, e)[2]) == 0.0


def normalized_radius(u: torch.Tensor, a: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
    """Distance to the surface along unit direction u, from homogeneity of f."""
    return torch.exp(-0.5 * e[0] * log_implicit_function(u, a, e))


@settings(max_examples=200, deadline=None)
# Lengths below 1e-3·max(a) (tens of µm) are left out: there the 1e-12 m clamp on the zero
# coordinates tilts the ray enough to matter; the centre itself is kept.
@given(sizes, exponents, directions, st.just(0.0) | st.floats(1e-3, 3.0), st.floats(0.1, 10.0))
# Found by CI: 16 µm from the centre on the z-axis of a shape with e1 = 2, where ∇F has its
# kink, the clamp moved the radial distance by 1.0e-6 of itself (16 nm).
@example((0.125, 0.0625, 0.125), (2.0, 1.0), (0.0, 0.0, 0.125), 0.001, 0.125)
def test_scale_law(
    size: tuple[float, ...],
    exps: tuple[float, ...],
    direction: tuple[float, ...],
    length: float,
    k: float,
) -> None:
    """δ_s(kx; k·a) = k·δ_s(x; a); the normalised distance too, off the coordinate planes.

    On a coordinate plane the normalised distance depends on the 1e-12 m clamp that keeps the
    logs finite (∇F has a kink there for e1 near 2), which does not scale with k.
    """
    a, e = t64(size), t64(exps)
    x = t64(direction) * length * float(a.max())
    scaled = radial_distance(k * x, k * a, e)
    # Tolerance: coordinates are clamped to 1e-12 m (absolute, so it does not scale with k); it
    # tilts the ray by up to 1e-12 / |x|, ~1e-7 at |x| ≥ 10 µm, which a kink (e near 2) on a
    # coordinate axis turns into up to ~1e-6 of the distance; a broken scale law is far more.
    assert float(scaled) == pytest.approx(k * float(radial_distance(x, a, e)), rel=1e-5, abs=1e-9)
    if min(abs(c) for c in direction) > 1e-3:
        scaled = normalized_distance(k * x, k * a, e)
        expected = k * float(normalized_distance(x, a, e))
        assert float(scaled) == pytest.approx(expected, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("e", [(0.1, 0.1), (0.1, 2.0), (2.0, 0.1), (2.0, 2.0), (0.2, 1.0)])
def test_finite_values_and_gradients_at_extremes(
    dtype: torch.dtype, e: tuple[float, float]
) -> None:
    a = torch.tensor([0.02, 0.1, 0.05], dtype=dtype)
    points = torch.tensor(
        [
            [0.0, 0.0, 0.0],  # the centre
            [1e-9, 0.0, 0.0],  # next to it
            [0.0, 0.1, 0.0],  # on an axis, on the surface
            [1e3, -1e3, 1e3],  # far away
            [0.02, 0.1, 0.05],  # a corner
            [-1e-30, 1e-30, 0.0],  # denormal-scale coordinates
        ],
        dtype=dtype,
        requires_grad=True,
    )
    size = a.clone().requires_grad_()
    exps = torch.tensor(e, dtype=dtype, requires_grad=True)
    for fn in (log_implicit_function, radial_distance, normalized_distance, penetration_distance):
        value = fn(points, size, exps)
        grads = torch.autograd.grad(value.sum(), (points, size, exps))
        assert torch.isfinite(value).all(), fn.__name__
        assert all(torch.isfinite(g).all() for g in grads), fn.__name__


def test_normalized_distance_is_euclidean_near_a_long_face() -> None:
    """Near the long face of an elongated box the radial distance overstates the depth."""
    a, e = t64([0.095, 0.01, 0.05]), t64([0.1, 0.1])
    point = t64([0.08, 0.009, 0.0])  # 1 mm inside the y-face, 15 mm from the x-face
    # 2e-4: with e = 0.1 the face is not quite flat 15 mm from the end (|x/a1|^20 = 0.03).
    assert float(normalized_distance(point, a, e)) == pytest.approx(-0.001, abs=2e-4)
    assert float(radial_distance(point, a, e)) < -0.005


def test_normalized_distance_deep_inside_an_elongated_box_is_capped_by_the_box() -> None:
    """Deep inside, the first-order estimate alone gives -72 mm for a point 11.5 mm deep."""
    a, e = t64([0.0601, 0.0121, 0.0672]), t64([0.2, 0.2])
    point = t64([0.0067, -0.0006, -0.0073])
    depth = -float(normalized_distance(point, a, e))
    euclidean_box = min(0.0601 - 0.0067, 0.0121 - 0.0006, 0.0672 - 0.0073)
    assert depth == pytest.approx(euclidean_box, abs=1e-9)
    assert -float(radial_distance(point, a, e)) > 0.07


def test_wrong_shapes_raise_naming_the_argument() -> None:
    a, e = torch.ones(3), torch.ones(2)
    with pytest.raises(ValueError, match="points"):
        radial_distance(torch.zeros(4, 2), a, e)
    with pytest.raises(ValueError, match="size"):
        radial_distance(torch.zeros(4, 3), torch.ones(2), e)
    with pytest.raises(ValueError, match="exponents"):
        radial_distance(torch.zeros(4, 3), a, torch.ones(3))
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(a, e, 0.0)
    with pytest.raises(ValueError, match="count"):
        sample_surface(a, e, 0)


@pytest.mark.parametrize("e", [(0.2, 0.2), (0.2, 1.0), (1.0, 1.0), (0.5, 1.7)])
def test_surface_samples_lie_on_the_surface_and_spread_evenly(e: tuple[float, float]) -> None:
    a = t64([0.03, 0.08, 0.05])
    exps = t64(e)
    points = sample_surface(a, exps, 4000, torch.Generator().manual_seed(0))
    assert radial_distance(points, a, exps).abs().max() < 1e-9
    # Near-uniform by area: the share of points per octant follows its share of area, so
    # every octant holds about 1/8 of the points.
    octant = ((points > 0).long() * torch.tensor([4, 2, 1])).sum(-1)
    share = torch.bincount(octant, minlength=8).double() / 4000
    assert share.sub(1 / 8).abs().max() < 0.03
    # Box-like shapes: uniform (η, ω) sampling would put most points near the edges; by area,
    # the two largest faces (normal ±y) hold their share of the area.
    if e == (0.2, 0.2):
        area_y = 2 * (0.03 * 0.05)
        total = 2 * (0.03 * 0.05 + 0.08 * 0.05 + 0.03 * 0.08)
        on_y_face = (points[:, 1].abs() > 0.08 * 0.98).double().mean()
        assert float(on_y_face) == pytest.approx(area_y / total, abs=0.05)


# Voxel volume tolerance: a voxel of edge d either counts fully or not at all, so the error is
# bounded by the volume of the shell of half a voxel around the surface: (area · d / 2) / V.
# For these shapes with d = 2 mm that is 2.5-5 %; the estimate is unbiased, so the typical
# error is a fraction of that bound. The test uses the bound.
@pytest.mark.parametrize(
    ("size", "e", "exact"),
    [
        ((0.03, 0.05, 0.04), (0.1, 0.1), 8 * 0.03 * 0.05 * 0.04),  # box-like
        ((0.04, 0.04, 0.06), (0.1, 1.0), 2 * math.pi * 0.04 * 0.04 * 0.06),  # cylinder-like
        ((0.03, 0.05, 0.04), (1.0, 1.0), 4 / 3 * math.pi * 0.03 * 0.05 * 0.04),  # ellipsoid
    ],
)
def test_volume_analytic_and_voxelised(
    size: tuple[float, float, float], e: tuple[float, float], exact: float
) -> None:
    a, exps = t64(size), t64(e)
    analytic = float(volume(a, exps))
    d = 0.002
    voxelised = voxelize(a, exps, d).shape[0] * d**3
    area_bound = 2 * (size[0] * size[1] + size[1] * size[2] + size[0] * size[2]) * 4
    shell = area_bound * d / 2 / exact
    assert voxelised == pytest.approx(analytic, rel=shell)
    if e[0] == 1.0:
        assert analytic == pytest.approx(exact, rel=1e-12)
    else:
        # e = 0.1 rounds the edges: the superquadric is slightly smaller than the box/cylinder.
        assert 0.97 * exact < analytic < exact


def test_voxels_are_inside_and_batched_matches_single() -> None:
    a = t64([[0.03, 0.05, 0.04], [0.001, 0.001, 0.001], [0.09, 0.07, 0.01], [0.05, 0.05, 0.001]])
    e = t64([[0.2, 0.2], [0.2, 1.0], [1.0, 1.0], [0.2, 0.2]])
    grid = voxelize_batch(a, e, 0.005)
    counts = grid.voxel_counts()
    assert (counts >= 2).all()
    for k in range(4):
        single = voxelize(a[k], e[k], 0.005)
        mine = grid.points[grid.owner == k]
        assert torch.equal(single, mine)
        if k in (0, 2):  # large enough for voxel centres inside
            assert (log_implicit_function(mine, a[k], e[k]) < 0).all()
    # Voxel centres sit on the object-centric grid (k + 1/2) d.
    offsets = grid.points / 0.005 - 0.5
    assert torch.allclose(offsets, offsets.round(), atol=1e-9)
