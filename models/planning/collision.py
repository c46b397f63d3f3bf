"""The pusher's swept path against the objects: candidates whose pusher would hit one are dropped.

The pusher is the simulator's finger (``sqpd.client.sim.world``): a capsule of radius
:data:`PUSHER_RADIUS` whose tip is the push start and whose shaft leans back
:data:`PUSHER_TILT` against the push direction. It comes down vertically onto the start, so
its swept path is every point above the final finger: in the push's own vertical plane, the
points (−u along the direction, z up from the tip) with z ≥ u·cot(tilt). That region, up to
:data:`SWEEP_HEIGHT` above the tip, is sampled once (:func:`sweep_template`) and tested
against every object's superquadric inflated as the official check inflates it (half-lengths
×1.1) plus the pusher radius. Metres, world frame.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from sqpd.models.geometry import log_implicit_function
from sqpd.models.poses import inverse_transform_points, quaternion_to_matrix
from sqpd.models.scene import SceneBatch

PUSHER_RADIUS = 0.006
PUSHER_TILT = math.radians(15.0)
#: Inflation of the objects' half-lengths (the official ``check_collision`` uses 1.1).
INFLATION = 1.1
#: How far above the tip the sweep is sampled, metres (above the tallest training object).
SWEEP_HEIGHT = 0.25
#: Spacing of the sweep's samples, metres.
SWEEP_SPACING = 0.005


def sweep_template(spacing: float = SWEEP_SPACING, height: float = SWEEP_HEIGHT) -> Tensor:
    """(P, 2) samples (u, z) of the swept region: u ≥ 0 metres behind the tip along the push,
    z ≥ 0 metres above it, with z ≥ u·cot(:data:`PUSHER_TILT`)."""
    zs = torch.arange(0.0, height + 1e-9, spacing, dtype=torch.float64)
    lean = math.tan(PUSHER_TILT)
    rows = []
    for z in zs.tolist():
        us = torch.arange(0.0, z * lean + 1e-9, spacing, dtype=torch.float64)
        rows.append(torch.stack([us, torch.full_like(us, z)], dim=-1))
    return torch.cat(rows)


_TEMPLATE = sweep_template()


def pusher_collides(scene: SceneBatch, start: Tensor, direction: Tensor) -> Tensor:
    """(S,) bool: the pusher coming down onto ``start`` hits an object of its scene.

    Only the (sequence, object) pairs whose bounding spheres come within the sweep's reach of
    the start are evaluated.

    Args:
        scene: S scenes (the objects at the step's poses).
        start: (S, 3) tip start positions. direction: (S, 3) unit push directions.
    """
    size = scene.sizes * INFLATION + PUSHER_RADIUS  # (S, N, 3)
    # Only the part of the sweep below the tallest inflated object can touch one (the
    # template's rows go up in z).
    top = (
        (scene.positions[..., 2] + size.norm(dim=-1))[scene.mask].max()
        if bool(scene.mask.any())
        else start.new_zeros(())
    )
    height = float(top - start[:, 2].min())
    template = _TEMPLATE[_TEMPLATE[:, 1] <= height + SWEEP_SPACING].to(scene.dtype)
    hit = torch.zeros(scene.num_scenes, dtype=torch.bool)
    if len(template) == 0:  # every object lies below the tips
        return hit
    reach = float(template[:, 0].max())
    gap = (scene.positions[..., :2] - start[:, None, :2]).norm(dim=-1)
    near = scene.mask & (gap <= size.norm(dim=-1) + reach)
    s, n = near.nonzero(as_tuple=True)
    if len(s) == 0:
        return hit
    u, z = template[:, 0], template[:, 1]
    back = -direction[s, None, :2] * u[None, :, None]  # (M, P, 2)
    points = torch.cat([start[s, None, :2] + back, start[s, None, 2:] + z[None, :, None]], -1)
    rotation = quaternion_to_matrix(scene.quaternions[s, n])  # (M, 3, 3)
    local = inverse_transform_points(rotation, scene.positions[s, n], points)  # (M, P, 3)
    inside = log_implicit_function(local, size[s, n, None], scene.exponents[s, n, None]) < 0.0
    return hit.index_put((s,), inside.any(-1), accumulate=True)
