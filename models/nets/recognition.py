"""Superquadric recognition network of SQPD-Net (thesis §2.4) and its loss (eq. 2.4.7).

The network reads one object's (partial) cloud ``points`` (B, N, 3), metres, world frame, with an
optional (B, N) mask for padding, and predicts a superquadric and its pose in the same frame:

* ``size`` (B, 3) half-lengths a1..a3, metres;
* ``exponents`` (B, 2) (e1, e2), no unit, in [0.2, 1.7];
* ``position`` (B, 3) centre, metres, world frame;
* ``quaternion`` (B, 4) orientation (x, y, z, w), unit norm, w ≥ 0 (object → world).

Input normalisation (the official one, spec §2): every object's cloud is centred on the mean
``c`` of its valid points and divided by the diagonal ``d = ‖max − min‖`` of their bounding box.
The network therefore sees a cloud of unit diagonal around the origin, and

* the translation head predicts the offset of the centre from the cloud mean in units of ``d``:
  ``position = c + d · t̂``; positions are translation-equivariant (moving the cloud moves the
  prediction by the same amount) and the network never sees absolute coordinates;
* the size bounds of §2.4.1, [0.03, 0.53], apply in those normalised units (as in the official
  code): ``size = d · (0.03 + 0.5 σ(·))``. Our objects have half-lengths of 1–10 cm, which metric
  bounds of [0.03, 0.53] m would not cover; a full view of a box has a normalised half-length of
  about 0.1–0.5;
* predictions are scale-equivariant: scaling the cloud scales sizes and offsets alike.

Architecture: DGCNN backbone (:mod:`sqpd.models.nets.dgcnn`) → global feature (1024) → four
heads, each an MLP global → 512 → 256 → out with LeakyReLU(0.2) between layers: shape
(2, ``0.2 + 1.5 σ``), size (3, ``0.03 + 0.5 σ``), translation (3, no activation), rotation (4,
L2-normalised, xyzw). The official network also feeds the surrounding scene points with a flag
channel (4 inputs); ours reads the object's points only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from sqpd.models.geometry import radial_distance
from sqpd.models.nets.dgcnn import (
    DGCNN_SMALL,
    DgcnnBackbone,
    DgcnnConfig,
    check_head,
    check_mask,
    check_points,
    config_from_dict,
    config_to_dict,
    normalise_cloud,
)
from sqpd.models.nets.dynamics import Mlp
from sqpd.models.poses import inverse_transform_points, quaternion_to_matrix


def _check_bounds(name: str, bounds: object) -> None:
    if (
        not isinstance(bounds, tuple)
        or len(bounds) != 2
        or not all(isinstance(v, float | int) for v in bounds)
        or not 0 < bounds[0] < bounds[1]
    ):
        raise ValueError(f"{name} must be a (low, high) tuple with 0 < low < high, got {bounds!r}")


@dataclass(frozen=True)
class RecognitionConfig:
    """Dimensions and output bounds of :class:`RecognitionNetwork` (defaults: the official ones).

    Attributes:
        backbone: the DGCNN backbone (``in_dim`` must be 3).
        head_dims: hidden widths of each of the four heads.
        negative_slope: LeakyReLU slope of the heads.
        exponent_bounds: (low, high) of e1 and e2.
        size_bounds: (low, high) of a1..a3, in units of the cloud's bounding-box diagonal.
    """

    backbone: DgcnnConfig = field(default_factory=DgcnnConfig)
    head_dims: tuple[int, ...] = (512, 256)
    negative_slope: float = 0.2
    exponent_bounds: tuple[float, float] = (0.2, 1.7)
    size_bounds: tuple[float, float] = (0.03, 0.53)

    def __post_init__(self) -> None:
        check_head(self.backbone, self.head_dims, self.negative_slope)
        _check_bounds("exponent_bounds", self.exponent_bounds)
        _check_bounds("size_bounds", self.size_bounds)

    @classmethod
    def small(cls) -> RecognitionConfig:
        """CPU preset: :data:`~sqpd.models.nets.dgcnn.DGCNN_SMALL` and (256, 128) heads."""
        return cls(backbone=DGCNN_SMALL, head_dims=(256, 128))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the backbone nested, tuples as lists)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RecognitionConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        return config_from_dict(cls, data)


@dataclass(frozen=True)
class RecognitionOutput:
    """Predicted superquadrics, world frame (see the module docstring for units).

    Attributes:
        size: (B, 3) half-lengths, metres.
        exponents: (B, 2) (e1, e2).
        position: (B, 3) centres, metres.
        quaternion: (B, 4) unit quaternions (x, y, z, w), w ≥ 0.
        centre: (B, 3) mean of each input cloud, metres (the normalisation's origin).
        scale: (B,) bounding-box diagonal of each input cloud, metres (its length unit).
    """

    size: Tensor
    exponents: Tensor
    position: Tensor
    quaternion: Tensor
    centre: Tensor
    scale: Tensor


class RecognitionNetwork(nn.Module):
    """Object cloud → superquadric size, exponents and pose; see the module docstring.

    Args:
        config: dimensions and bounds (default: the official ones).
    """

    def __init__(self, config: RecognitionConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else RecognitionConfig()
        self.backbone = DgcnnBackbone(config.backbone)
        width, hidden, slope = config.backbone.global_dim, config.head_dims, config.negative_slope
        self.shape_head = Mlp(width, (*hidden, 2), slope)
        self.size_head = Mlp(width, (*hidden, 3), slope)
        self.position_head = Mlp(width, (*hidden, 3), slope)
        self.rotation_head = Mlp(width, (*hidden, 4), slope)

    def forward(self, points: Tensor, mask: Tensor | None = None) -> RecognitionOutput:
        """Recognise one superquadric per cloud.

        Args:
            points: (B, N, 3) object points, metres, world frame.
            mask: optional (B, N) bool, True for real points (padding is ignored).

        Returns:
            :class:`RecognitionOutput`, world frame, metres.
        """
        cfg = self.config
        mask = check_points("points", points, mask)
        normalised, centre, scale = normalise_cloud(points, mask)
        _, feature = self.backbone(normalised, mask)
        e_lo, e_hi = cfg.exponent_bounds
        a_lo, a_hi = cfg.size_bounds
        exponents = e_lo + (e_hi - e_lo) * torch.sigmoid(self.shape_head(feature))
        size = (a_lo + (a_hi - a_lo) * torch.sigmoid(self.size_head(feature))) * scale[:, None]
        position = centre + self.position_head(feature) * scale[:, None]
        raw = self.rotation_head(feature)
        quaternion = raw / raw.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        sign = torch.where(quaternion[:, 3:] < 0, -1.0, 1.0).to(quaternion.dtype)
        return RecognitionOutput(size, exponents, position, quaternion * sign, centre, scale)


def recognition_loss(
    size: Tensor,
    exponents: Tensor,
    position: Tensor,
    quaternion: Tensor,
    surface_points: Tensor,
    mask: Tensor | None = None,
    length_unit: Tensor | None = None,
) -> Tensor:
    """Recognition loss L_r (eq. 2.4.7): mean squared radial distance of the true surface.

    The true surface points are mapped into each predicted superquadric's frame,
    ``x' = Rᵀ (x − t)``, and their radial distance ``δ_s`` (eq. 2.1.3,
    :func:`sqpd.models.geometry.radial_distance`) to the predicted surface is squared and
    averaged over points and batch.

    Args:
        size: (B, 3) predicted half-lengths, metres.
        exponents: (B, 2) predicted (e1, e2).
        position: (B, 3) predicted centres, metres, same frame as ``surface_points``.
        quaternion: (B, 4) predicted orientations (x, y, z, w) (normalised here).
        surface_points: (B, S, 3) samples of each object's true surface, metres, same frame
            (the dataset's ``surface_points`` are world-frame at the pose before the push).
        mask: optional (B, S) bool of the real samples.
        length_unit: optional (B,) lengths that every distance is divided by, e.g.
            :attr:`RecognitionOutput.scale`, which gives the official loss in normalised units
            (unit diagonal); by default the loss is in m².

    Returns:
        Scalar mean of ``δ_s²`` (m², or squared ``length_unit``).
    """
    if size.ndim != 2 or size.shape[1] != 3:
        raise ValueError(f"size must have shape (B, 3), got {tuple(size.shape)}")
    b = size.shape[0]
    for name, value, dim in (
        ("exponents", exponents, 2),
        ("position", position, 3),
        ("quaternion", quaternion, 4),
    ):
        if value.shape != (b, dim):
            raise ValueError(f"{name} must have shape ({b}, {dim}), got {tuple(value.shape)}")
    if surface_points.ndim != 3 or surface_points.shape[0] != b or surface_points.shape[2] != 3:
        raise ValueError(
            f"surface_points must have shape ({b}, S, 3), got {tuple(surface_points.shape)}"
        )
    rotation = quaternion_to_matrix(quaternion)
    local = inverse_transform_points(rotation, position, surface_points)
    distance = radial_distance(local, size.unsqueeze(1), exponents.unsqueeze(1))  # (B, S)
    if length_unit is not None:
        if length_unit.shape != (b,):
            raise ValueError(f"length_unit must have shape ({b},), got {tuple(length_unit.shape)}")
        distance = distance / length_unit.unsqueeze(1)
    squared = distance * distance
    if mask is None:
        return squared.mean()
    check_mask(mask, tuple(surface_points.shape[:2]))
    weight = mask.to(squared.dtype)
    return (squared * weight).sum() / weight.sum().clamp_min(1.0)
