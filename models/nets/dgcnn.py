"""DGCNN EdgeConv backbone (Wang et al. 2019) shared by segmentation and recognition (§2.3–2.4).

Shapes: the input is a batch of point sets ``x`` (B, N, C_in) (C_in = 3 for xyz, in whatever unit
the caller normalised to) with an optional validity mask (B, N) bool; the output is the per-point
local feature (B, N, Σ edge_dims) (the concatenation of every EdgeConv layer's output) and the
max-pooled global feature (B, global_dim).

Each EdgeConv layer builds the k-nearest-neighbour graph in the layer's *input* feature space
(recomputed per layer, the "dynamic graph"; every point is its own nearest neighbour) and computes

    h_i = max_{j ∈ kNN(i)} LeakyReLU(W · [x_i, x_j − x_i])

with one shared linear map ``W`` (out, 2·C) per layer, no bias and no batch norm (as the official
SQPD-Net backbone, spec §2). Two exact rewrites make it cheap on a CPU:

* project then gather: ``W · [x_i, x_j − x_i] = (W1 − W2) x_i + W2 x_j`` where ``W = [W1 | W2]``,
  so every point is projected once, (B, N, out), and only the projections ``W2 x_j`` are gathered,
  instead of building the (B, N, k, 2C) edge tensor and multiplying it;
* LeakyReLU (slope > 0) is strictly increasing, so the max over neighbours is taken before the
  activation: ``h_i = LeakyReLU((W1 − W2) x_i + max_j W2 x_j)``.

Both are bit-for-bit the same function as the textbook form (up to float rounding); the tests
compare them. The local features then go through a point-wise linear map Σ edge_dims → global_dim
(no bias) and LeakyReLU, and a max over the valid points gives the global feature.

Weight layout: ``edge_convs.{l}.weight`` is (out_l, 2·in_l) with the columns of ``x_i`` first
and those of ``x_j − x_i`` second; the reference DGCNN code concatenates ``(x_j − x_i, x_i)``,
so importing its weights swaps the two column halves. ``global_conv.weight`` is
(global_dim, Σ edge_dims).

Presets: :data:`DGCNN_DEFAULT` (the official k = 20, (64, 64, 128, 256), 1024) and
:data:`DGCNN_SMALL` (k = 10, (32, 32, 64, 128), 512: about 3× cheaper on this 2-core CPU, see
``platform-notes.md``; for runs that must train here).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, TypeVar

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_Config = TypeVar("_Config", bound="DataclassInstance")


def _check_dims(name: str, dims: object) -> None:
    if (
        not isinstance(dims, tuple)
        or len(dims) == 0
        or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in dims)
    ):
        raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {dims!r}")


@dataclass(frozen=True)
class DgcnnConfig:
    """Dimensions of :class:`DgcnnBackbone` (defaults: the official SQPD-Net backbone).

    Attributes:
        in_dim: input channels per point (3 = xyz).
        k: neighbours per point (self included); clamped to the number of points at run time.
        edge_dims: output width of each EdgeConv layer.
        global_dim: width of the max-pooled global feature.
        negative_slope: LeakyReLU slope (must be > 0 so that max and activation commute).
    """

    in_dim: int = 3
    k: int = 20
    edge_dims: tuple[int, ...] = (64, 64, 128, 256)
    global_dim: int = 1024
    negative_slope: float = 0.2

    def __post_init__(self) -> None:
        for name in ("in_dim", "k", "global_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        _check_dims("edge_dims", self.edge_dims)
        if not 0.0 < self.negative_slope < 1.0:
            raise ValueError(f"negative_slope must lie in (0, 1), got {self.negative_slope}")

    @property
    def local_dim(self) -> int:
        """Width of the concatenated per-point local feature (512 for the defaults)."""
        return sum(self.edge_dims)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DgcnnConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        return config_from_dict(cls, data)


def config_to_dict(config: DataclassInstance) -> dict[str, Any]:
    """JSON-ready dict of a network config dataclass, in field order: tuples become lists and a
    nested :class:`DgcnnConfig` (a ``backbone``) its own :meth:`~DgcnnConfig.to_dict`."""
    values: dict[str, Any] = {}
    for f in fields(config):
        value = getattr(config, f.name)
        if isinstance(value, DgcnnConfig):
            value = value.to_dict()
        elif isinstance(value, tuple):
            value = list(value)
        values[f.name] = value
    return values


def config_from_dict(cls: type[_Config], data: Mapping[str, Any]) -> _Config:
    """Inverse of :func:`config_to_dict`: lists become tuples and a ``backbone`` entry a
    :class:`DgcnnConfig`; keys that are not fields of ``cls`` raise ValueError."""
    unknown = set(data) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}")
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    if "backbone" in values:
        values["backbone"] = DgcnnConfig.from_dict(values["backbone"])
    return cls(**values)


def check_head(backbone: object, head_dims: object, negative_slope: float) -> None:
    """The settings every point network's config shares (raises ValueError): ``backbone`` a
    :class:`DgcnnConfig` reading xyz (``in_dim`` 3), ``head_dims`` a non-empty tuple of positive
    ints and the heads' LeakyReLU slope in [0, 1)."""
    if not isinstance(backbone, DgcnnConfig):
        raise ValueError(f"backbone must be a DgcnnConfig, got {type(backbone).__name__}")
    if backbone.in_dim != 3:
        raise ValueError(f"backbone.in_dim must be 3 (xyz), got {backbone.in_dim}")
    _check_dims("head_dims", head_dims)
    if not 0.0 <= negative_slope < 1.0:
        raise ValueError(f"negative_slope must lie in [0, 1), got {negative_slope}")


DGCNN_DEFAULT = DgcnnConfig()
"""The official backbone: k = 20, EdgeConv (64, 64, 128, 256), 1024-d global feature."""

DGCNN_SMALL = DgcnnConfig(k=10, edge_dims=(32, 32, 64, 128), global_dim=512)
"""A CPU preset: k = 10 and halved widths (local 256, global 512)."""


def check_points(name: str, points: Tensor, mask: Tensor | None, dim: int = 3) -> Tensor:
    """Validate (B, N, dim) ``points`` and an optional (B, N) bool ``mask``; return the mask.

    Raises:
        ValueError: wrong shapes or dtype, or a set with no valid point (the message names it).
    """
    if points.ndim != 3 or points.shape[-1] != dim or points.shape[1] < 1:
        raise ValueError(f"{name} must have shape (B, N, {dim}), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {points.dtype}")
    if mask is None:
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    check_mask(mask, tuple(points.shape[:2]))
    if not bool(mask.any(dim=1).all()):
        raise ValueError("mask must keep at least one point of every set")
    return mask


def check_mask(mask: Tensor, shape: tuple[int, ...]) -> None:
    """``mask`` must be a bool tensor of ``shape`` (raises ValueError)."""
    if mask.shape != shape or mask.dtype != torch.bool:
        raise ValueError(
            f"mask must be a bool tensor of shape {shape}, got {mask.dtype} {tuple(mask.shape)}"
        )


def knn_indices(features: Tensor, k: int, mask: Tensor | None = None) -> Tensor:
    """Indices of the ``k`` nearest neighbours of every point in feature space (self included).

    The ranking uses ``‖x_j‖² − 2 x_i·x_j`` (the squared distance less the row constant
    ``‖x_i‖²``), one fused ``baddbmm``.

    Args:
        features: (B, N, C).
        k: neighbours (≤ N).
        mask: optional (B, N) bool; invalid points are never chosen while enough valid ones
            exist.

    Returns:
        (B, N, k) int64 indices into dimension 1.
    """
    sq = (features * features).sum(-1).unsqueeze(1)  # (B, 1, N)
    score = torch.baddbmm(sq, features, features.transpose(1, 2), alpha=-2.0)
    if mask is not None:
        score = score.masked_fill(~mask.unsqueeze(1), float("inf"))
    return score.topk(k, dim=-1, largest=False, sorted=False).indices


def gather_neighbours(values: Tensor, index: Tensor) -> Tensor:
    """``values[b, index[b, i, j]]``: (B, N, C) values and (B, N, k) indices → (B, N, k, C)."""
    b, n, c = values.shape
    offset = torch.arange(b, device=values.device).view(b, 1, 1) * n
    flat = (index + offset).reshape(-1)
    return values.reshape(b * n, c)[flat].reshape(*index.shape, c)


class EdgeConv(nn.Module):
    """One EdgeConv layer ``max_j LeakyReLU(W [x_i, x_j − x_i])``, computed as project-then-gather.

    Args:
        in_dim: input channels C; out_dim: output channels; negative_slope: LeakyReLU slope.
    """

    def __init__(self, in_dim: int, out_dim: int, negative_slope: float) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.negative_slope = negative_slope
        self.weight = nn.Parameter(torch.empty(out_dim, 2 * in_dim))
        nn.init.kaiming_uniform_(self.weight, a=5**0.5)  # nn.Linear's default

    def forward(self, x: Tensor, index: Tensor, mask: Tensor | None = None) -> Tensor:
        """(B, N, C) features, (B, N, k) neighbour indices, optional (B, N) mask → (B, N, out).

        Neighbours outside ``mask`` are left out of the max (every valid point has itself).
        """
        w_centre, w_diff = self.weight[:, : self.in_dim], self.weight[:, self.in_dim :]
        centre = x @ (w_centre - w_diff).T  # (B, N, out)
        neighbours = gather_neighbours(x @ w_diff.T, index)  # (B, N, k, out)
        if mask is not None:
            valid = gather_neighbours(mask.unsqueeze(-1), index)  # (B, N, k, 1)
            neighbours = neighbours.masked_fill(~valid, float("-inf"))
        pooled = neighbours.amax(dim=2)
        return nn.functional.leaky_relu(centre + pooled, self.negative_slope)


class DgcnnBackbone(nn.Module):
    """EdgeConv backbone: (B, N, C_in) points → (B, N, local_dim) local, (B, global_dim) global.

    Args:
        config: dimensions (default: :data:`DGCNN_DEFAULT`).
    """

    def __init__(self, config: DgcnnConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else DgcnnConfig()
        widths = (config.in_dim, *config.edge_dims)
        self.edge_convs = nn.ModuleList(
            EdgeConv(widths[i], widths[i + 1], config.negative_slope)
            for i in range(len(config.edge_dims))
        )
        self.global_conv = nn.Linear(config.local_dim, config.global_dim, bias=False)

    def forward(self, points: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Local and global features.

        Args:
            points: (B, N, C_in) point sets (a normalised frame chosen by the caller).
            mask: optional (B, N) bool, True for real points; padded points take no part in
                any neighbourhood or in the pooling, and their local features are zero.

        Returns:
            ``(local, global)``: (B, N, Σ edge_dims) and (B, global_dim).

        Raises:
            ValueError: wrong shapes, or a set without valid points.
        """
        cfg = self.config
        mask = check_points("points", points, mask, cfg.in_dim)
        k = min(cfg.k, points.shape[1])
        partial = None if bool(mask.all()) else mask  # skip the masking when nothing is padded
        x = points
        outputs: list[Tensor] = []
        for conv in self.edge_convs:
            x = conv(x, knn_indices(x, k, partial), partial)
            if partial is not None:
                x = x.masked_fill(~partial.unsqueeze(-1), 0.0)
            outputs.append(x)
        local = torch.cat(outputs, dim=-1)
        lifted = nn.functional.leaky_relu(self.global_conv(local), cfg.negative_slope)
        if partial is not None:
            lifted = lifted.masked_fill(~partial.unsqueeze(-1), float("-inf"))
        pooled = lifted.amax(dim=1)
        return local, pooled


def masked_centre_and_diagonal(points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean of the valid points and the diagonal ‖max − min‖ of their bounding box.

    Args:
        points: (B, N, 3); mask: (B, N) bool (at least one valid point per set).

    Returns:
        ``(centre, diagonal)``: (B, 3) and (B,), in the unit of ``points``; a zero diagonal
        (a single point, or coincident points) is replaced by 1, as in the official code.
    """
    weight = mask.to(points.dtype).unsqueeze(-1)
    centre = (points * weight).sum(1) / weight.sum(1)
    big = torch.finfo(points.dtype).max
    upper = points.masked_fill(~mask.unsqueeze(-1), -big).amax(1)
    lower = points.masked_fill(~mask.unsqueeze(-1), big).amin(1)
    diagonal = (upper - lower).norm(dim=-1)
    diagonal = torch.where(diagonal > 0, diagonal, torch.ones_like(diagonal))
    return centre, diagonal


def normalise_cloud(points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The official input normalisation of the point networks: ``(points − centre) / diagonal``.

    Args:
        points: (B, N, 3); mask: (B, N) bool (at least one valid point per set).

    Returns:
        ``(normalised, centre, diagonal)``: (B, N, 3) points of unit bounding-box diagonal
        around their mean, and the (B, 3) centre and (B,) diagonal of
        :func:`masked_centre_and_diagonal`.
    """
    centre, diagonal = masked_centre_and_diagonal(points, mask)
    return (points - centre.unsqueeze(1)) / diagonal.view(-1, 1, 1), centre, diagonal
