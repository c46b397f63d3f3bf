"""Contact features of the dynamics network: how close each object is to the ego and the pusher.

The encoded inputs (:mod:`sqpd.models.nets.dynamics_encoding`) give every object's pose and size
in the ego's planar frame; whether two objects touch, or where the pusher first meets one, is a
function of those that an MLP has to learn from data. Contact-aware learned simulators (FIGNet,
SDF-based graph networks) feed such distances to their edges instead. This module computes them
from ``x`` and ``a`` alone, so they are ego-frame quantities and the network stays
SE(2)-equivariant.

Each object's footprint is its superquadric's horizontal cross-section, the superellipse
``|x/a1|^(2/e2) + |y/a2|^(2/e2) = 1`` turned by the object's yaw in the ego frame, sampled at
:data:`OUTLINE_POINTS` polar angles. Distances to a footprint are radial (along the ray from its
centre), exact for circles and on a box's axes, a little long near a box's corners. Per column
(object) of ``x``, in metres and the ego frame:

====  ==========================================================================================
0     gap: the smallest distance between the ego's and the object's outlines (0 for the ego)
1–2   contact direction: unit vector from the ego's centre towards the closest point pair
3–4   contact point: the ego's outline point of the closest pair
5     reach: pusher travel from the push start until it meets the object (clipped; 0.2 m
      when the push line misses it)
6     clearance: the smallest distance between the push line and the outline less the pusher's
      radius (negative where the line crosses the object; clipped to ±0.1 m)
====  ==========================================================================================

Rows of padded columns (confidence 0) are zero.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

#: Contact features per column.
CONTACT_DIM = 7
#: Rows of :func:`contact_features` that are lengths (scaled with the network's length scale).
CONTACT_LENGTH_ROWS = (0, 3, 4, 5, 6)
#: Polar samples of each footprint outline.
OUTLINE_POINTS = 48
#: Radius of the pusher's tip the reach and clearance are computed for (m).
PUSHER_RADIUS = 0.006
#: Reach written when the push line misses an object, and its clip range (m).
NO_REACH = 0.2
REACH_RANGE = (-0.05, NO_REACH)
CLEARANCE_LIMIT = 0.1


@functools.lru_cache(maxsize=8)
def _angles(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    theta = torch.arange(OUTLINE_POINTS, dtype=torch.float64) * (2.0 * math.pi / OUTLINE_POINTS)
    return theta.cos().to(device, dtype), theta.sin().to(device, dtype)


def _radius(cos: Tensor, sin: Tensor, shape: Tensor) -> Tensor:
    """Polar radius of the superellipses ``shape`` (..., 3: a1, a2, e2) in the directions
    (cos, sin) (..., K), computed in logarithms so that small exponents neither overflow nor
    underflow: (..., K)."""
    a1, a2, e2 = shape[..., 0:1], shape[..., 1:2], shape[..., 2:3]
    power = 2.0 / e2
    log_x = power * torch.log(cos.abs().clamp_min(1e-12) / a1)
    log_y = power * torch.log(sin.abs().clamp_min(1e-12) / a2)
    return torch.exp(-0.5 * e2 * torch.logaddexp(log_x, log_y))


def _radial_distance(points: Tensor, centre: Tensor, turn: Tensor, shape: Tensor) -> Tensor:
    """Radial distance (m) of ``points`` (..., K, 2) outside the footprints of ``shape``
    (..., 3: a1, a2, e2) at ``centre`` (..., 2) turned by ``turn`` (..., 2: cos, sin of the
    yaw); negative inside: (..., K)."""
    rel = points - centre.unsqueeze(-2)
    c, s = turn[..., 0:1], turn[..., 1:2]
    local_x = c * rel[..., 0] + s * rel[..., 1]
    local_y = c * rel[..., 1] - s * rel[..., 0]
    length = torch.hypot(local_x, local_y).clamp_min(1e-9)
    return length - _radius(local_x / length, local_y / length, shape)


def contact_features(x: Tensor, a: Tensor) -> Tensor:
    """The contact features of encoded inputs (see the module docstring).

    Args:
        x: (E, 13, M) encoded scene features per ego (column 0 = the ego).
        a: (E, 5) encoded push per ego: start (x, y, height), (cos, sin) of the direction.

    Returns:
        (E, M, 7) features per column, metres (lengths) and unit vectors, ego frame.
    """
    e, _, m = x.shape
    cos, sin = _angles(x.dtype, x.device)
    columns = x.transpose(1, 2)  # (E, M, 13)
    centre = columns[..., 1:3]  # (E, M, 2)
    yaw = 2.0 * torch.atan2(columns[..., 6], columns[..., 7])  # the twist of the quaternion
    turn = torch.stack((yaw.cos(), yaw.sin()), -1)  # (E, M, 2)
    shape = torch.stack(
        (
            columns[..., 8].clamp_min(1e-4),
            columns[..., 9].clamp_min(1e-4),
            columns[..., 12].clamp(0.05, 2.0),
        ),
        -1,
    )  # (E, M, 3): a1, a2, e2
    radius = _radius(cos, sin, shape)  # (E, M, K)
    # The outline points: centre + radius (cos(θ + yaw), sin(θ + yaw)).
    c, s = turn[..., 0:1], turn[..., 1:2]
    outline = centre.unsqueeze(-2) + radius.unsqueeze(-1) * torch.stack(
        (c * cos - s * sin, s * cos + c * sin), -1
    )  # (E, M, K, 2)

    # In one call: the other objects' points against the ego (0), and the ego's points against
    # each other object (1).
    ego = outline[:, :1].expand(e, m, -1, -1)
    distance = _radial_distance(
        torch.stack((outline, ego)),
        torch.stack((centre[:, :1].expand(e, m, 2), centre)),
        torch.stack((turn[:, :1].expand(e, m, 2), turn)),
        torch.stack((shape[:, :1].expand(e, m, 3), shape)),
    )  # (2, E, M, K)
    nearest, index = distance.min(-1)  # (2, E, M)
    d1, d2 = nearest[0], nearest[1]
    first = d1 <= d2
    gap = torch.minimum(d1, d2).clamp_min(0.0)
    points = torch.stack((outline, ego)).gather(3, index[..., None, None].expand(2, e, m, 1, 2))
    other_point, ego_point = points[0, :, :, 0], points[1, :, :, 0]
    # The ego's outline point of the pair: the radial foot of the other's point, or its own.
    foot = other_point * (1.0 - d1 / other_point.norm(dim=-1).clamp_min(1e-9)).unsqueeze(-1)
    contact = torch.where(first.unsqueeze(-1), foot, ego_point)
    direction = contact / contact.norm(dim=-1, keepdim=True).clamp_min(1e-9)

    start, push = a[:, None, None, 0:2], a[:, None, None, 3:5]
    rel = outline - start
    along = (rel * push).sum(-1)  # (E, M, K)
    lateral = rel[..., 0] * push[..., 1] - rel[..., 1] * push[..., 0]
    hit = lateral.abs() <= PUSHER_RADIUS
    meet = along - torch.sqrt((PUSHER_RADIUS**2 - lateral.square()).clamp_min(0.0))
    # Where the push line crosses an outline segment (k, k + 1), minus the pusher's radius.
    v0, v1 = lateral, lateral.roll(-1, -1)
    u0, u1 = along, along.roll(-1, -1)
    crosses = (v0 * v1) <= 0
    share = v0 / torch.where(v0 == v1, 1.0, v0 - v1)
    cut = u0 + (u1 - u0) * share - PUSHER_RADIUS
    candidates = torch.where(torch.stack((hit, crosses)), torch.stack((meet, cut)), NO_REACH)
    reach = candidates.amin(-1).amin(0).clamp(*REACH_RANGE)
    # Clearance: outside, the line's distance to the outline; crossing, minus how far it cuts
    # in (the smaller lateral extent on either side), both less the pusher's radius.
    crossing = crosses.any(-1)
    inside = torch.minimum(lateral.amax(-1), -lateral.amin(-1))
    clearance = torch.where(crossing, -inside, lateral.abs().amin(-1)) - PUSHER_RADIUS
    clearance = clearance.clamp(-CLEARANCE_LIMIT, CLEARANCE_LIMIT)

    features = torch.cat(
        (gap.unsqueeze(-1), direction, contact, reach.unsqueeze(-1), clearance.unsqueeze(-1)), -1
    )
    # Zero: the ego's pair rows (0–4) of column 0, padded columns, anything not finite.
    keep = (columns[..., 0] > 0).unsqueeze(-1) & features.isfinite()
    keep[:, 0, :5] = False
    return torch.where(keep, features, 0.0)
