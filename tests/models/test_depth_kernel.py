"""The shared per-point depth of the kernels (models/depth_kernel.py) against the torch columns."""

from __future__ import annotations

import pytest
import torch

from sqpd.models.columns import _shape_table, voxel_depth_gradient, voxel_depths
from sqpd.models.configs import Distance
from sqpd.models.depth_kernel import point_depths

F64 = torch.float64
DISTANCES: tuple[Distance, ...] = ("normalized", "radial")


@pytest.mark.parametrize("distance", DISTANCES)
def test_point_depth_is_that_of_the_torch_columns(distance: Distance) -> None:
    generator = torch.Generator().manual_seed(0)
    sizes = 0.01 + 0.09 * torch.rand(64, 3, generator=generator, dtype=F64)
    exponents = 0.1 + 1.9 * torch.rand(64, 2, generator=generator, dtype=F64)
    owner = torch.arange(64).repeat_interleave(500)
    # Points in the objects' boxes, some on the coordinate planes (the clamp of |q| at ε).
    points = (2 * torch.rand(len(owner), 3, generator=generator, dtype=F64) - 1) * sizes[owner]
    points[::7, 0] = 0.0
    shape = _shape_table(sizes, exponents)[owner]
    terms = voxel_depths(points, shape, distance)
    assert 0.2 < float(terms.active.double().mean()) < 0.95  # inside and outside both tested
    ours = point_depths(points, shape, distance)
    # torch and libm may round a log or exp differently in the last bit.
    torch.testing.assert_close(ours[:, 0], terms.depth, rtol=1e-12, atol=1e-16)
    gradient = voxel_depth_gradient(terms)
    torch.testing.assert_close(ours[:, 1:], gradient, rtol=1e-9, atol=1e-12)
