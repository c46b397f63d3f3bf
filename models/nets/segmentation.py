"""Point-cloud segmentation network of SQPD-Net (thesis §2.3) and its Hungarian-matched loss.

The network reads a scene cloud ``points`` (B, N, 3), metres, any frame (the world frame of the
dataset), with the table points already removed or masked out, and returns for every point a
probability over ``max_objects`` object slots (B, N, K), softmax over K. Object slots carry no
identity: the loss matches them to the ground-truth objects per scene (Hungarian algorithm).

Architecture (official dimensions, spec §3):

* input normalisation (inside :meth:`SegmentationNetwork.forward`): subtract the mean of the
  valid points and divide by their bounding-box diagonal, so the output does not depend on where
  the scene is or how large it is (the official "global" normalisation);
* DGCNN backbone (:mod:`sqpd.models.nets.dgcnn`) → per-point local feature (512) and global
  feature (1024);
* point-wise MLP on [local_i, global] (1536) → 512 → 256 → 128 → K logits, LeakyReLU(0.2) after
  each hidden layer, softmax over K. The first layer's global half is applied once per cloud and
  broadcast (the same function, N times cheaper). Unlike the official code there is no LeakyReLU
  on the logits before the softmax, and the layers have biases.

Labels used by the loss and the metric: (B, N) int, ``−1`` = ignore (table, padding), ``k`` in
``0 … counts[b] − 1`` = object k of the scene. The dataset's ``labels_before`` (0 = table,
i + 1 = object i) maps to these as ``labels_before − 1``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from sqpd.models.nets.dgcnn import (
    DGCNN_SMALL,
    DgcnnBackbone,
    DgcnnConfig,
    check_head,
    check_points,
    config_from_dict,
    config_to_dict,
    normalise_cloud,
)

#: Probabilities are clamped to [EPS, 1 − EPS] before the logarithms of the loss (as official).
PROBABILITY_EPS = 1e-7


@dataclass(frozen=True)
class SegmentationConfig:
    """Dimensions of :class:`SegmentationNetwork` (defaults: the official ones, K = 4 objects).

    Attributes:
        backbone: the DGCNN backbone (``in_dim`` must be 3).
        head_dims: hidden widths of the point-wise head (each followed by LeakyReLU).
        max_objects: K, the number of object slots (softmax channels).
        negative_slope: LeakyReLU slope of the head.
        normalize: centre the cloud on its mean and divide by its bounding-box diagonal.
    """

    backbone: DgcnnConfig = field(default_factory=DgcnnConfig)
    head_dims: tuple[int, ...] = (512, 256, 128)
    max_objects: int = 4
    negative_slope: float = 0.2
    normalize: bool = True

    def __post_init__(self) -> None:
        check_head(self.backbone, self.head_dims, self.negative_slope)
        if not isinstance(self.max_objects, int) or self.max_objects < 1:
            raise ValueError(f"max_objects must be a positive int, got {self.max_objects!r}")

    @classmethod
    def small(cls, max_objects: int = 4) -> SegmentationConfig:
        """CPU preset: :data:`~sqpd.models.nets.dgcnn.DGCNN_SMALL` and a (256, 128, 64) head."""
        return cls(backbone=DGCNN_SMALL, head_dims=(256, 128, 64), max_objects=max_objects)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the backbone nested, tuples as lists)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SegmentationConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        return config_from_dict(cls, data)


class SegmentationNetwork(nn.Module):
    """Scene cloud → per-point object-slot probabilities; see the module docstring.

    Args:
        config: dimensions (default: the official ones).
    """

    def __init__(self, config: SegmentationConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else SegmentationConfig()
        self.backbone = DgcnnBackbone(config.backbone)
        widths = (config.backbone.local_dim + config.backbone.global_dim, *config.head_dims)
        self.head = nn.ModuleList(
            nn.Linear(widths[i], widths[i + 1]) for i in range(len(config.head_dims))
        )
        self.logits = nn.Linear(config.head_dims[-1], config.max_objects)

    def forward_logits(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        """Per-point logits (B, N, K) of (B, N, 3) points (metres) and an optional (B, N) mask."""
        mask = check_points("points", points, mask)
        if self.config.normalize:
            points = normalise_cloud(points, mask)[0]
        local, global_feature = self.backbone(points, mask)
        slope = self.config.negative_slope
        first = self.head[0]
        assert isinstance(first, nn.Linear)
        split = local.shape[-1]
        h = local @ first.weight[:, :split].T
        h = h + (global_feature @ first.weight[:, split:].T + first.bias).unsqueeze(1)
        h = nn.functional.leaky_relu(h, slope)
        for layer in self.head[1:]:
            h = nn.functional.leaky_relu(layer(h), slope)
        out: Tensor = self.logits(h)
        return out

    def forward(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        """Per-point probabilities over the K object slots.

        Args:
            points: (B, N, 3) scene points, metres (table removed or masked out).
            mask: optional (B, N) bool, True for real points (padding is ignored).

        Returns:
            (B, N, K) probabilities, summing to 1 over K (also on padded points).
        """
        return torch.softmax(self.forward_logits(points, mask), dim=-1)


def _check_labels(probabilities: Tensor, labels: Tensor, counts: Tensor | None) -> Tensor:
    if probabilities.ndim != 3:
        raise ValueError(
            f"probabilities must have shape (B, N, K), got {tuple(probabilities.shape)}"
        )
    b, n, k = probabilities.shape
    if labels.shape != (b, n) or labels.is_floating_point() or labels.dtype == torch.bool:
        raise ValueError(
            f"labels must be an integer tensor of shape ({b}, {n}), got "
            f"{labels.dtype} {tuple(labels.shape)}"
        )
    labels = labels.long()
    if counts is None:
        counts = (labels.amax(dim=1) + 1).clamp_min(0)
    if counts.shape != (b,) or counts.is_floating_point():
        raise ValueError(f"counts must be an integer tensor of shape ({b},), got {counts.shape}")
    counts = counts.long().to(labels.device)
    if bool((counts < 0).any()) or bool((counts > k).any()):
        raise ValueError(f"counts must lie in [0, {k}] (K = probabilities.shape[-1]), got {counts}")
    if bool((labels < -1).any()) or bool((labels >= counts.unsqueeze(1)).any()):
        raise ValueError("labels must lie in [-1, counts[b] - 1] for every scene b")
    return counts


def _one_hot(labels: Tensor, k: int, dtype: torch.dtype) -> Tensor:
    """(B, N) labels with −1 = ignore → (B, N, K) one-hot (all-zero rows for ignored points)."""
    return nn.functional.one_hot(labels.clamp_min(0), k).to(dtype) * (labels >= 0).unsqueeze(-1).to(
        dtype
    )


def soft_iou(probabilities: Tensor, targets: Tensor, valid: Tensor) -> Tensor:
    """Soft IoU matrix of eq. 2.3.4 between predicted channels j and target objects k.

    Args:
        probabilities: (B, N, K) predicted memberships in [0, 1].
        targets: (B, N, K) target memberships (one-hot, zero rows for ignored points).
        valid: (B, N) bool, the points that count.

    Returns:
        (B, K, K) ``C[b, j, k] = Σ p_ij y_ik / (Σ p_ij + Σ y_ik − Σ p_ij y_ik)`` over valid
        points (denominator floored at 1e-10).
    """
    p = probabilities * valid.unsqueeze(-1).to(probabilities.dtype)
    overlap = p.transpose(1, 2) @ targets  # (B, K, K)
    union = p.sum(1).unsqueeze(2) + targets.sum(1).unsqueeze(1) - overlap
    return overlap / union.clamp_min(1e-10)


def _assign(iou: np.ndarray[Any, Any], count: int) -> list[int]:
    """Permutation of the K channels: entry k < count is the channel matched to object k
    (maximising the summed IoU), the unmatched channels follow in ascending order."""
    k = iou.shape[0]
    if count == 0:
        return list(range(k))
    rows, cols = linear_sum_assignment(iou[:, :count], maximize=True)
    matched = [0] * count
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        matched[c] = r
    used = set(matched)
    return matched + [j for j in range(k) if j not in used]


def _permutations(iou: Tensor, counts: Tensor) -> Tensor:
    table = iou.detach().to("cpu", torch.float64).numpy()
    rows = [_assign(table[b], int(c)) for b, c in enumerate(counts.tolist())]
    return torch.tensor(rows, dtype=torch.long, device=iou.device).view(iou.shape[0], -1)


class SegmentationMatch(NamedTuple):
    """Result of :func:`match_labels`.

    Attributes:
        permutation: (B, K) int64; column k of the reordered prediction is channel
            ``permutation[b, k]`` (k < counts[b]: the channel matched to object k).
        iou: (B, K) IoU of each ground-truth object with its matched channel, NaN for k ≥ count.
        mean_iou: (B,) mean of ``iou`` over the scene's objects (NaN for a scene without any).
    """

    permutation: Tensor
    iou: Tensor
    mean_iou: Tensor


def match_labels(
    probabilities: Tensor, labels: Tensor, counts: Tensor | None = None, hard: bool = True
) -> SegmentationMatch:
    """Hungarian matching of predicted channels to ground-truth objects, and the matched IoU.

    Args:
        probabilities: (B, N, K) predicted memberships (e.g. the network's softmax).
        labels: (B, N) int, −1 = ignore, 0 … counts[b] − 1 = objects.
        counts: (B,) objects per scene (default: ``labels.max() + 1`` per scene).
        hard: match and score the arg-max segmentation (the metric; default) rather than the
            soft probabilities (what the loss matches on).

    Returns:
        The permutation and the IoU after matching. The result does not depend on how the
        ground-truth objects are numbered.
    """
    counts = _check_labels(probabilities, labels, counts)
    k = probabilities.shape[-1]
    labels = labels.long()
    with torch.no_grad():
        pred = probabilities.detach()
        if hard:
            pred = nn.functional.one_hot(pred.argmax(-1), k).to(pred.dtype)
        iou = soft_iou(pred, _one_hot(labels, k, pred.dtype), labels >= 0)
        perm = _permutations(iou, counts)
        matched = iou.gather(1, perm.unsqueeze(1)).squeeze(1)  # iou[b, perm[b, k], k]
    real = torch.arange(k, device=counts.device).unsqueeze(0) < counts.unsqueeze(1)
    matched_iou = torch.where(real, matched, torch.full_like(matched, float("nan")))
    mean = matched_iou.nansum(1) / counts.to(matched.dtype)
    mean = torch.where(counts > 0, mean, torch.full_like(mean, float("nan")))
    return SegmentationMatch(perm, matched_iou, mean)


def hungarian_segmentation_loss(
    probabilities: Tensor, labels: Tensor, counts: Tensor | None = None
) -> Tensor:
    """Segmentation loss L_s (eqs. 2.3.4–2.3.6): Hungarian matching on soft IoU, then BCE.

    Per scene the K × counts[b] soft-IoU matrix (eq. 2.3.4) between predicted channels and the
    scene's ground-truth objects is maximised by ``scipy.optimize.linear_sum_assignment``
    (eq. 2.3.5, no gradient through the matching); the channels are reordered so that column k
    is the channel matched to object k and the unmatched channels follow (their target is 0).
    The loss is the binary cross-entropy summed over the K channels and averaged over the valid
    points of the batch (eq. 2.3.6), with probabilities clamped to [1e-7, 1 − 1e-7].

    Args:
        probabilities: (B, N, K) predicted memberships in [0, 1].
        labels: (B, N) int: −1 = ignore (table, padding), 0 … counts[b] − 1 = objects.
        counts: (B,) int objects per scene (default: ``labels.max() + 1`` per scene).

    Returns:
        Scalar loss (nats per point); 0 if no point is valid.
    """
    counts = _check_labels(probabilities, labels, counts)
    labels = labels.long()
    k = probabilities.shape[-1]
    valid = labels >= 0
    targets = _one_hot(labels, k, probabilities.dtype)
    p = probabilities.clamp(PROBABILITY_EPS, 1.0 - PROBABILITY_EPS)
    with torch.no_grad():
        perm = _permutations(soft_iou(p, targets, valid), counts)
    reordered = p.gather(2, perm.unsqueeze(1).expand(-1, p.shape[1], -1))
    bce = -(targets * torch.log(reordered) + (1.0 - targets) * torch.log1p(-reordered)).sum(-1)
    weight = valid.to(p.dtype)
    return (bce * weight).sum() / weight.sum().clamp_min(1.0)
