"""Superquadric geometry (thesis §2.1): implicit function, distances, sampling, voxels, volume.

A superquadric is given by its size ``a = (a1, a2, a3)`` (half-lengths, metres) and exponents
``e = (e1, e2)`` (no unit). All points are in the superquadric's own frame. Every function is
batched by broadcasting over leading dimensions, works in float32 and float64, and is
differentiable.

Numerical safety: the implicit function is evaluated in log space, so ``|x / a| ** (2 / e)``
never overflows far from the shape nor underflows near its centre, for exponents down to 0.1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

# The exponent bounds the geometry is tested for (networks clamp their outputs to narrower ones)
# are the wire schema's, defined once there so that the torch-free client knows them too.

# Coordinates are clamped to at least this magnitude (metres) before taking logs. It keeps the
# log finite at the centre and on the coordinate planes; 1e-12 m is far below any voxel size.
_COORD_EPS = 1e-12


def _check_shape_args(points: Tensor, size: Tensor, exponents: Tensor) -> None:
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    if size.shape[-1:] != (3,):
        raise ValueError(f"size must have shape (..., 3), got {tuple(size.shape)}")
    if exponents.shape[-1:] != (2,):
        raise ValueError(f"exponents must have shape (..., 2), got {tuple(exponents.shape)}")


def log_implicit_function(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Log of the implicit function ``f`` of eq. 2.1.2 (``log f < 0`` inside, ``0`` on the surface).

    Args:
        points: (..., 3) points in the superquadric frame, metres.
        size: (..., 3) half-lengths a1, a2, a3, metres, broadcastable against ``points``.
        exponents: (..., 2) shape exponents e1, e2, broadcastable against ``points``.

    Returns:
        (...) ``log f(x; s)``.
    """
    _check_shape_args(points, size, exponents)
    e1 = exponents[..., 0]
    e2 = exponents[..., 1]
    log_ratio = torch.log(points.abs().clamp_min(_COORD_EPS)) - torch.log(size)
    log_xy = torch.logsumexp((2.0 / e2).unsqueeze(-1) * log_ratio[..., :2], dim=-1)
    log_z = (2.0 / e1) * log_ratio[..., 2]
    return torch.logaddexp((e2 / e1) * log_xy, log_z)


def implicit_function(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Implicit function ``f`` of eq. 2.1.2: < 1 inside, 1 on the surface, > 1 outside.

    Shapes as in :func:`log_implicit_function`. May overflow to inf far outside for small
    exponents; prefer :func:`log_implicit_function` or :func:`radial_distance` in computations.
    """
    return torch.exp(log_implicit_function(points, size, exponents))


def surface_radius(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Distance from the centre to the surface along the ray through each point (metres).

    Because ``f`` is homogeneous, ``f(λx) = λ^(2/e1) f(x)``, the surface point on the ray is
    ``x · f(x)^(-e1/2)`` and its norm ``‖x‖ · f(x)^(-e1/2)`` does not depend on ``‖x‖``. It is
    computed in log space so that it stays finite at the centre and far away.

    Shapes as in :func:`log_implicit_function`; returns (...).
    """
    clamped = points.abs().clamp_min(_COORD_EPS)
    log_norm = 0.5 * torch.log((clamped * clamped).sum(-1))
    log_f = log_implicit_function(clamped, size, exponents)
    return torch.exp(log_norm - 0.5 * exponents[..., 0] * log_f)


def radial_distance(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Signed radial distance ``δ_s`` of eq. 2.1.3: ``‖x‖ (1 − f^(−e1/2))``, negative inside.

    Args:
        points: (..., 3) points in the superquadric frame, metres.
        size: (..., 3) half-lengths, metres.
        exponents: (..., 2) exponents e1, e2.

    Returns:
        (...) distance in metres along the ray from the centre: negative inside the shape,
        zero on the surface, positive outside. It is exact for spheres and a close, smooth
        approximation of the Euclidean distance otherwise.
    """
    clamped = points.abs().clamp_min(_COORD_EPS)
    norm = torch.sqrt((clamped * clamped).sum(-1))
    return norm - surface_radius(clamped, size, exponents)


def normalized_distance(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Radial distance corrected by the angle between the ray and the surface normal (metres).

    ``δ_n = δ_s · cos φ``, where φ is the angle between the ray from the centre and the
    gradient of the implicit function. Because ``F = f^(e1/2)`` is homogeneous of degree 1,
    ``x · ∇F = F``, so ``cos φ = F / (‖x‖ ‖∇F‖)`` and ``δ_n = (F − 1) / ‖∇F‖``: the first-order
    (Taubin) estimate of the Euclidean distance. It is exact on the flat faces of box-like
    shapes, where the radial distance ``δ_s`` overstates a shallow penetration near the long
    face of an elongated box by the ratio of its lengths. Inside, the depth is also capped by
    the distance to the bounding box, ``min_k (a_k − |x_k|)``, a true upper bound on the depth
    (exact for boxes), which removes the estimate's overshoot deep inside elongated shapes.
    Same sign convention as :func:`radial_distance`; shapes as there.
    """
    _check_shape_args(points, size, exponents)
    e1 = exponents[..., 0]
    e2 = exponents[..., 1]
    clamped = points.abs().clamp_min(_COORD_EPS)
    log_ratio = torch.log(clamped) - torch.log(size)
    scaled_xy = (2.0 / e2).unsqueeze(-1) * log_ratio[..., :2]
    log_xy = torch.logsumexp(scaled_xy, dim=-1)
    term_xy = (e2 / e1) * log_xy
    term_z = (2.0 / e1) * log_ratio[..., 2]
    # ∇F / F = (w s_x / x, w s_y / y, (1 − w) / z): w and s are softmax weights of the terms.
    w = torch.sigmoid(term_xy - term_z)
    s_xy = torch.softmax(scaled_xy, dim=-1)
    g = torch.cat((w.unsqueeze(-1) * s_xy, (1 - w).unsqueeze(-1)), dim=-1) / clamped
    norm = torch.sqrt((clamped * clamped).sum(-1))
    cosine = 1.0 / (norm * g.norm(dim=-1))
    distance = radial_distance(points, size, exponents) * cosine
    # Deep inside, the first-order estimate measures to the face that dominates F, not to the
    # nearest one. A superquadric with exponents ≤ 2 lies inside its box |x_k| ≤ a_k, so the
    # depth of an inside point is at most min_k (a_k − |x_k|): cap it there.
    box_depth = (size - points.abs()).amin(-1).clamp_min(0.0)
    capped: Tensor = torch.where(distance < 0, torch.maximum(distance, -box_depth), distance)
    return capped


def penetration_distance(points: Tensor, size: Tensor, exponents: Tensor) -> Tensor:
    """Penetration distance ``δ_p = max(0, −δ_s)`` of eq. 3.1.1 (metres, ≥ 0, zero outside).

    Shapes as in :func:`radial_distance`.
    """
    return torch.relu(-radial_distance(points, size, exponents))


def _signed_power(value: Tensor, exponent: Tensor | float) -> Tensor:
    return torch.sign(value) * value.abs().pow(exponent)


def surface_points(size: Tensor, exponents: Tensor, eta: Tensor, omega: Tensor) -> Tensor:
    """Surface points of eq. 2.1.1 at inclination ``eta`` and azimuth ``omega`` (radians).

    Args:
        size: (3,) half-lengths, metres.
        exponents: (2,) exponents e1, e2.
        eta: (M,) inclinations in [−π/2, π/2].
        omega: (M,) azimuths in [−π, π].

    Returns:
        (M, 3) points on the surface, metres, in the superquadric frame.
    """
    e1, e2 = exponents[0], exponents[1]
    ce, se = _signed_power(torch.cos(eta), e1), _signed_power(torch.sin(eta), e1)
    cw, sw = _signed_power(torch.cos(omega), e2), _signed_power(torch.sin(omega), e2)
    return torch.stack((size[0] * ce * cw, size[1] * ce * sw, size[2] * se), dim=-1)


def sample_surface(
    size: Tensor, exponents: Tensor, count: int, generator: torch.Generator | None = None
) -> Tensor:
    """Sample ``count`` points near-uniformly (by area) on one superquadric's surface.

    The explicit form (eq. 2.1.1) is evaluated on a dense (η, ω) grid; each grid cell's surface
    area is estimated from the cross product of its edge vectors, and ``count`` cells are drawn
    with probability proportional to area, then a uniform point within the cell is mapped to the
    surface. Plain uniform (η, ω) sampling would crowd points at the corners of box-like shapes.

    Args:
        size: (3,) half-lengths, metres.
        exponents: (2,) exponents e1, e2 in [0.1, 2].
        count: number of points.
        generator: optional torch generator for reproducible sampling.

    Returns:
        (count, 3) surface points in the superquadric frame, dtype of ``size``.
    """
    if size.shape != (3,) or exponents.shape != (2,):
        raise ValueError(
            f"size must be (3,) and exponents (2,), got {tuple(size.shape)}, "
            f"{tuple(exponents.shape)}"
        )
    if count <= 0:
        raise ValueError(f"count must be positive, got {count}")
    dtype = size.dtype
    resolution = 128
    eta_edges = torch.linspace(-math.pi / 2, math.pi / 2, resolution + 1, dtype=torch.float64)
    omega_edges = torch.linspace(-math.pi, math.pi, 2 * resolution + 1, dtype=torch.float64)
    a64, e64 = size.detach().double(), exponents.detach().double()
    eta_grid, omega_grid = torch.meshgrid(eta_edges, omega_edges, indexing="ij")
    corners = surface_points(a64, e64, eta_grid.flatten(), omega_grid.flatten())
    corners = corners.reshape(resolution + 1, 2 * resolution + 1, 3)
    d_eta = corners[1:, :-1] - corners[:-1, :-1]
    d_omega = corners[:-1, 1:] - corners[:-1, :-1]
    area = torch.linalg.cross(d_eta, d_omega).norm(dim=-1).flatten()
    cells = torch.multinomial(area / area.sum(), count, replacement=True, generator=generator)
    row, col = cells // (2 * resolution), cells % (2 * resolution)
    jitter = torch.rand((count, 2), generator=generator, dtype=torch.float64)
    eta = eta_edges[row] + jitter[:, 0] * (eta_edges[1] - eta_edges[0])
    omega = omega_edges[col] + jitter[:, 1] * (omega_edges[1] - omega_edges[0])
    return surface_points(a64, e64, eta, omega).to(dtype)


@dataclass(frozen=True)
class VoxelGrid:
    """Object-centric voxels of M objects as one ragged list, grouped by vertical column.

    Voxels of a column are contiguous, columns of an object are contiguous, objects in order.

    Attributes:
        points: (V, 3) voxel centres, each in its own object's frame, metres.
        owner: (V,) index of the object each voxel belongs to, ascending.
        column_xy: (C, 2) the (x, y) of each column in its object's frame, metres.
        column_layers: (C,) n: a column holds 2n voxels, centred at z = (k + 1/2) d, −n ≤ k < n.
        column_owner: (C,) object of each column. column_first: (C,) its first voxel.
        object_column_first: (M,) each object's first column. object_column_count: (M,).
        voxel_size: the voxel edge d, metres.
    """

    points: Tensor
    owner: Tensor
    column_xy: Tensor
    column_layers: Tensor
    column_owner: Tensor
    column_first: Tensor
    object_column_first: Tensor
    object_column_count: Tensor
    voxel_size: float

    def voxel_counts(self) -> Tensor:
        """(M,) number of voxels of each object."""
        return torch.bincount(self.owner, minlength=self.object_column_count.shape[0])


@dataclass(frozen=True)
class ColumnGrid:
    """Every (x, y) column of each object's voxel grid, empty ones included, without voxels.

    Object m's columns form a ``2 h_x × 2 h_y`` rectangle, row-major: column ``(ix, iy)`` is
    ``first[m] + ix · 2 h_y + iy``, centred at ``x = (ix − h_x + 1/2) d``,
    ``y = (iy − h_y + 1/2) d`` in the object's frame. The voxels are those of
    :func:`voxelize_batch`: a column with ``n`` layers holds the 2n centres
    ``z = (k − n + 1/2) d``, ``0 ≤ k < 2n``; ``n = 0`` marks a column outside the shape.

    Attributes:
        half: (M, 2) long, ``(h_x, h_y)``.
        first: (M,) long, each object's first column.
        layers: (C,) long, ``n`` of each column.
        voxel_size: the voxel edge d, metres.
    """

    half: Tensor
    first: Tensor
    layers: Tensor
    voxel_size: float


def _check_voxel_args(sizes: Tensor, exponents: Tensor, voxel_size: float) -> None:
    if sizes.ndim != 2 or sizes.shape[-1] != 3:
        raise ValueError(f"sizes must have shape (M, 3), got {tuple(sizes.shape)}")
    if exponents.shape != (sizes.shape[0], 2):
        raise ValueError(f"exponents must have shape (M, 2), got {tuple(exponents.shape)}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")


def _column_layout(
    a: Tensor, e: Tensor, d: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """All rectangle columns of M ≥ 1 objects (see :class:`ColumnGrid`), in object order.

    Args:
        a: (M, 3) half-lengths, metres (no grad). e: (M, 2) exponents. d: voxel edge, metres.

    Returns:
        half (M, 2) long, columns per object (M,) long, and per column (C,): owner (long),
        x and y (metres, object frame), layers n (long, after the thin-shape rescue).
    """
    count = a.shape[0]
    half = torch.ceil(a[:, :2] / d).long().clamp_min(1)  # n per axis in x, y: 2n columns
    columns = (2 * half).prod(-1)
    owner = torch.repeat_interleave(torch.arange(count), columns)
    local = torch.arange(int(columns.sum())) - (torch.cumsum(columns, 0) - columns)[owner]
    ny = 2 * half[owner, 1]
    x = ((local // ny) - half[owner, 0] + 0.5).to(a.dtype) * d
    y = ((local % ny) - half[owner, 1] + 0.5).to(a.dtype) * d
    ao, eo = a[owner], e[owner]
    e1, e2 = eo[:, 0], eo[:, 1]
    log_xy = torch.logaddexp(
        (2 / e2) * (torch.log(x.abs()) - torch.log(ao[:, 0])),
        (2 / e2) * (torch.log(y.abs()) - torch.log(ao[:, 1])),
    )
    # 1 − g^(e2/e1) in log space; ≤ 0 means the column misses the shape.
    radial = torch.exp((e2 / e1) * log_xy)
    z_max = ao[:, 2] * (1 - radial).clamp_min(0).pow(e1 / 2)
    layers = torch.floor(z_max / d + 0.5).long()  # centres (k + 1/2) d with |z| < z_max
    # An object with no voxel centre inside keeps one layer, so that every object has voxels.
    innermost = torch.full((count,), float("inf"), dtype=radial.dtype)
    innermost = innermost.scatter_reduce(0, owner, radial, reduce="amin")
    empty = torch.zeros(count, dtype=torch.long).scatter_add(0, owner, layers) == 0
    rescue = empty[owner] & ((radial < 1) | (radial <= innermost[owner]))
    layers = torch.where(rescue, torch.ones_like(layers), layers)
    return half, columns, owner, x, y, layers


def voxel_columns(sizes: Tensor, exponents: Tensor, voxel_size: float) -> ColumnGrid:
    """The columns of :func:`voxelize_batch`'s voxels, without building the voxels.

    Args:
        sizes: (M, 3) half-lengths, metres.
        exponents: (M, 2) exponents e1, e2.
        voxel_size: voxel edge ``d``, metres.

    Returns:
        Every column of every object's rectangle, with its layer count (0 where empty).
    """
    _check_voxel_args(sizes, exponents, voxel_size)
    a, e = sizes.detach(), exponents.detach()
    if a.shape[0] == 0:
        empty_long = torch.zeros(0, dtype=torch.long)
        return ColumnGrid(torch.zeros((0, 2), dtype=torch.long), empty_long, empty_long, voxel_size)
    half, columns, _, _, _, layers = _column_layout(a, e, voxel_size)
    return ColumnGrid(half, torch.cumsum(columns, 0) - columns, layers, voxel_size)


def voxelize_batch(sizes: Tensor, exponents: Tensor, voxel_size: float) -> VoxelGrid:
    """Object-centric voxels of many superquadrics at once, as one ragged list.

    Each object gets a grid symmetric about its centre, with voxel centres at
    ``(k + 1/2) · voxel_size`` along each axis, so that the volume estimate ``K · d³`` is
    unbiased for shapes aligned with their axes. The voxels kept are those whose centre lies
    inside the shape. Vectorised over objects, and column by column: for each (x, y) column the
    inside interval in z follows in closed form from eq. 2.1.2,
    ``|z| < a3 (1 − g^(e2/e1))^(e1/2)`` with ``g = |x/a1|^(2/e2) + |y/a2|^(2/e2)``, so the cost is
    the number of columns plus the number of voxels kept, not the bounding box volume.
    A shape with no voxel centre inside (thinner than a voxel) keeps the voxels at z = ±d/2 of
    its columns that are inside (or of its innermost column, if none is), so that it still has
    voxels; its volume estimate is then too large, as it must be at that resolution.

    Args:
        sizes: (M, 3) half-lengths, metres.
        exponents: (M, 2) exponents e1, e2.
        voxel_size: voxel edge ``d``, metres.

    Returns:
        The voxels, grouped by column, columns grouped by object. Every object has at least
        two voxels.
    """
    _check_voxel_args(sizes, exponents, voxel_size)
    a, e = sizes.detach(), exponents.detach()
    count = a.shape[0]
    if count == 0:
        empty_long = torch.zeros(0, dtype=torch.long)
        return VoxelGrid(
            a.new_zeros((0, 3)),
            empty_long,
            a.new_zeros((0, 2)),
            empty_long,
            empty_long,
            empty_long,
            torch.zeros(count, dtype=torch.long),
            torch.zeros(count, dtype=torch.long),
            voxel_size,
        )
    d = voxel_size
    _, _, owner, x, y, layers = _column_layout(a, e, d)
    kept = layers > 0
    owner, x, y, layers = owner[kept], x[kept], y[kept], layers[kept]
    per_column = 2 * layers
    column = torch.repeat_interleave(torch.arange(owner.shape[0]), per_column)
    column_first = torch.cumsum(per_column, 0) - per_column
    k = torch.arange(int(per_column.sum())) - column_first[column]
    z = (k - layers[column] + 0.5).to(a.dtype) * d
    columns_per_object = torch.bincount(owner, minlength=count)
    return VoxelGrid(
        points=torch.stack((x[column], y[column], z), dim=-1),
        owner=owner[column],
        column_xy=torch.stack((x, y), dim=-1),
        column_layers=layers,
        column_owner=owner,
        column_first=column_first,
        object_column_first=torch.cumsum(columns_per_object, 0) - columns_per_object,
        object_column_count=columns_per_object,
        voxel_size=voxel_size,
    )


def voxelize(size: Tensor, exponents: Tensor, voxel_size: float) -> Tensor:
    """Centres of the voxels of edge ``voxel_size`` inside one superquadric.

    Args:
        size: (3,) half-lengths, metres.
        exponents: (2,) exponents e1, e2.
        voxel_size: voxel edge ``d``, metres.

    Returns:
        (K, 3) voxel centres in the superquadric frame (metres), dtype of ``size``; see
        :func:`voxelize_batch` for the grid.
    """
    if size.shape != (3,) or exponents.shape != (2,):
        raise ValueError(
            f"size must be (3,) and exponents (2,), got {tuple(size.shape)}, "
            f"{tuple(exponents.shape)}"
        )
    return voxelize_batch(size[None], exponents[None], voxel_size).points


def volume(size: Tensor, exponents: Tensor) -> Tensor:
    """Analytic volume of superquadrics (m³): ``2 a1 a2 a3 e1 e2 B(e1/2 + 1, e1) B(e2/2, e2/2)``.

    Jaklič, Leonardis and Solina, *Segmentation and Recovery of Superquadrics* (2000), §2.6.
    ``B`` is the beta function. Checks: a sphere (e = 1, 1) gives 4/3 π a³; e → 0 gives the box
    8 a1 a2 a3; (e1 → 0, e2 = 1) gives the cylinder 2π a1 a2 a3.

    Args:
        size: (..., 3) half-lengths, metres.
        exponents: (..., 2) exponents e1, e2.

    Returns:
        (...) volumes, m³.
    """

    def log_beta(x: Tensor, y: Tensor) -> Tensor:
        return torch.lgamma(x) + torch.lgamma(y) - torch.lgamma(x + y)

    e1, e2 = exponents[..., 0], exponents[..., 1]
    log_v = log_beta(e1 / 2 + 1, e1) + log_beta(e2 / 2, e2 / 2)
    return 2 * size.prod(-1) * e1 * e2 * torch.exp(log_v)
