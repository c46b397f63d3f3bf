"""The compiled surface sampling against the torch sampling (models/refinement.py) it replaces
in the compiled surface stage."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sqpd.models.refinement import _object_samples
from sqpd.models.sampling_kernel import object_samples

F64 = torch.float64


def random_shapes(count: int, seed: int) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """``count`` shapes: half-lengths 5 mm – 8 cm, exponents 0.1–2 (boxes to pinched)."""
    generator = torch.Generator().manual_seed(seed)
    sizes = 0.005 + 0.075 * torch.rand(count, 3, generator=generator, dtype=F64)
    exponents = 0.1 + 1.9 * torch.rand(count, 2, generator=generator, dtype=F64)
    return [(tuple(a), tuple(e)) for a, e in zip(sizes.tolist(), exponents.tolist(), strict=True)]


@pytest.mark.parametrize("spacing", [0.002, 0.0035, 0.01])
def test_the_compiled_samples_are_the_torch_samples(spacing: float) -> None:
    shapes = random_shapes(12, seed=int(spacing * 1e4))
    shapes.append(((0.03, 0.02, 0.05), (0.2, 0.2)))  # a box: edges and corners sampled
    shapes.append(((0.002, 0.05, 0.0005), (1.0, 0.2)))  # thinner than one spacing
    for size, exponents in shapes:
        points, counts, centre, radius, _ = _object_samples(size, exponents, spacing, 1)
        ours, bounds, patches = object_samples(np.array(size), np.array(exponents), spacing)
        assert ours.shape == tuple(points.shape)
        assert np.array_equal(np.diff(bounds), counts.numpy())
        assert bounds[0] == 0
        assert bounds[-1] == len(ours)
        # libm and torch may round a log or exp differently in the last bit.
        np.testing.assert_allclose(ours, points.numpy(), rtol=0.0, atol=1e-15)
        np.testing.assert_allclose(patches[:, :3], centre.numpy(), rtol=0.0, atol=1e-15)
        np.testing.assert_allclose(patches[:, 3], radius.numpy(), rtol=0.0, atol=1e-15)
        # The patch boxes hold their samples, tightly (up to the rounding of centre ± half).
        starts = bounds[:-1]
        low = np.minimum.reduceat(ours, starts, axis=0)
        high = np.maximum.reduceat(ours, starts, axis=0)
        np.testing.assert_allclose(patches[:, 4:7] - patches[:, 7:], low, rtol=1e-15, atol=1e-17)
        np.testing.assert_allclose(patches[:, 4:7] + patches[:, 7:], high, rtol=1e-15, atol=1e-17)
