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


def _radius(cos: Tensor, sin: Tensor, a1: Tensor, a2: Tensor, e2: Tensor) -> Tensor:
    """Polar radius of the superellipse (a1, a2, e2) in the directions (cos, sin), computed in
    logarithms so that small exponents neither overflow nor underflow."""
    power = 2.0 / e2
    terms = torch.stack(
        (
            power * (cos.abs().clamp_min(1e-12) / a1).log(),
            power * (sin.abs().clamp_min(1e-12) / a2).log(),
        ),
        -1,
    )
    return torch.exp(-e2 / 2.0 * torch.logsumexp(terms, -1))


def _radial_distance(points: Tensor, centre: Tensor, yaw: Tensor, shape: Tensor) -> Tensor:
    """Radial distance (m) of ``points`` (..., K, 2) outside the footprints of ``shape``
    (..., 3: a1, a2, e2) at ``centre`` (..., 2) and ``yaw`` (...,); negative inside."""
    rel = points - centre.unsqueeze(-2)
    c, s = yaw.cos().unsqueeze(-1), yaw.sin().unsqueeze(-1)
    local_x = c * rel[..., 0] + s * rel[..., 1]
    local_y = -s * rel[..., 0] + c * rel[..., 1]
    length = torch.sqrt(local_x.square() + local_y.square()).clamp_min(1e-9)
    a1, a2, e2 = (shape[..., k].unsqueeze(-1) for k in range(3))
    return length - _radius(local_x / length, local_y / length, a1, a2, e2)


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
    confidence = x[:, 0]  # (E, M)
    centre = x[:, 1:3].transpose(1, 2)  # (E, M, 2)
    yaw = 2.0 * torch.atan2(x[:, 6], x[:, 7])  # (E, M): the twist of the column's quaternion
    shape = torch.stack(
        (x[:, 8].clamp_min(1e-4), x[:, 9].clamp_min(1e-4), x[:, 12].clamp(0.05, 2.0)), -1
    )  # (E, M, 3)
    radius = _radius(cos, sin, shape[..., :1], shape[..., 1:2], shape[..., 2:3])  # (E, M, K)
    turn_c, turn_s = yaw.cos().unsqueeze(-1), yaw.sin().unsqueeze(-1)
    px = centre[..., :1] + radius * (turn_c * cos - turn_s * sin)
    py = centre[..., 1:] + radius * (turn_s * cos + turn_c * sin)
    outline = torch.stack((px, py), -1)  # (E, M, K, 2)

    ego = outline[:, :1].expand(e, m, -1, -1)
    ego_shape, ego_centre, ego_yaw = shape[:, :1].expand(e, m, 3), centre[:, :1], yaw[:, :1]
    # Other objects' points against the ego, and the ego's points against each other object.
    other_to_ego = _radial_distance(
        outline, ego_centre.expand(e, m, 2), ego_yaw.expand(e, m), ego_shape
    )
    ego_to_other = _radial_distance(ego, centre, yaw, shape)
    d1, k1 = other_to_ego.min(-1)
    d2, k2 = ego_to_other.min(-1)
    first = d1 <= d2
    gap = torch.minimum(d1, d2).clamp_min(0.0)
    other_point = outline.gather(2, k1[..., None, None].expand(e, m, 1, 2))[:, :, 0]
    ego_point = ego.gather(2, k2[..., None, None].expand(e, m, 1, 2))[:, :, 0]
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
    share = v0 / torch.where(v0 == v1, torch.ones_like(v0), v0 - v1)
    cut = u0 + (u1 - u0) * share - PUSHER_RADIUS
    reach = torch.minimum(
        torch.where(hit, meet, torch.full_like(meet, NO_REACH)).amin(-1),
        torch.where(crosses, cut, torch.full_like(cut, NO_REACH)).amin(-1),
    ).clamp(*REACH_RANGE)
    # Clearance: outside, the line's distance to the outline; crossing, minus how far it cuts
    # in (the smaller lateral extent on either side), both less the pusher's radius.
    crossing = crosses.any(-1)
    inside = torch.minimum(lateral.amax(-1), -lateral.amin(-1))
    clearance = torch.where(crossing, -inside, lateral.abs().amin(-1)) - PUSHER_RADIUS
    clearance = clearance.clamp(-CLEARANCE_LIMIT, CLEARANCE_LIMIT)

    is_ego = torch.zeros(m, dtype=torch.bool, device=x.device)
    is_ego[0] = True
    pair = ~is_ego[None, :, None]
    features = torch.cat(
        (
            (gap.unsqueeze(-1) * pair),
            direction * pair,
            contact * pair,
            reach.unsqueeze(-1),
            clearance.unsqueeze(-1),
        ),
        -1,
    )
    real = (confidence > 0).unsqueeze(-1)
    return torch.where(real & features.isfinite(), features, torch.zeros_like(features))
