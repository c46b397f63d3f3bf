"""``sqpd train segmentation``: fit the SQPD-Net segmentation network on the dataset's clouds.

Every clean record of the train and val splits is loaded once (``cloud_before`` (P, 3), world
frame, metres, and ``labels_before`` (P,)), so an epoch is a loop over shuffled tensors in memory.
Each training step draws a fresh random subset of ``points`` points per cloud (seeded, without
replacement); validation uses one fixed subset per cloud (drawn once from ``seed``), so that its
figures are comparable from epoch to epoch.

Labels: the dataset's ``labels_before`` (0 = table if kept, i + 1 = object i) become
``labels_before − 1`` (−1 = ignored), and the scene's ``n_objects`` is the object count of the
Hungarian loss (:func:`~sqpd.models.nets.segmentation.hungarian_segmentation_loss`). Validation
runs every epoch: the loss and the matched mean IoU of the arg-max segmentation
(:func:`~sqpd.models.nets.segmentation.match_labels`, averaged over the scenes); the checkpoint
with the highest validation mean IoU is kept as ``best``; ``last`` holds the resumable state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from sqpd.models.checkpoints import save_point_network
from sqpd.models.data import load_split_arrays
from sqpd.models.nets.segmentation import (
    SegmentationConfig,
    SegmentationNetwork,
    hungarian_segmentation_loss,
    match_labels,
)
from sqpd.models.training.common import Monitor, PointTrainConfig, check_positive, fit, set_seed


@dataclass(frozen=True)
class SegmentationTrainConfig(PointTrainConfig):
    """Settings of a segmentation training run.

    The shared settings are :class:`PointTrainConfig`'s (by default 16 clouds per step and
    1024 points per cloud; ``preset`` "small" is :meth:`SegmentationConfig.small`).

    Attributes:
        grad_clip: gradient-norm clip.
    """

    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("grad_clip", self.grad_clip)

    def network_config(self) -> SegmentationConfig:
        """The network's dimensions for :attr:`preset`."""
        return SegmentationConfig.small() if self.preset == "small" else SegmentationConfig()


@dataclass(frozen=True)
class SegmentationSplit:
    """A split in memory.

    Attributes:
        clouds: (S, P, 3) float32 scene clouds, world frame, metres.
        labels: (S, P) int64, −1 = ignore (table), k = object k.
        counts: (S,) int64 objects per scene.
    """

    clouds: Tensor
    labels: Tensor
    counts: Tensor


def load_segmentation_split(
    data: str | Path, split: str, limit: int | None = None, max_objects: int | None = None
) -> SegmentationSplit:
    """Load ``cloud_before``/``labels_before`` of every clean record of ``split`` (at most
    ``limit`` scenes); check that no scene has more than ``max_objects`` objects."""
    arrays = load_split_arrays(data, split, ("cloud_before", "labels_before"))
    if limit is not None:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    counts = arrays["n_objects"].long()
    if max_objects is not None and bool((counts > max_objects).any()):
        raise ValueError(
            f"{split}: scenes with up to {int(counts.max())} objects, but the network has "
            f"{max_objects} slots"
        )
    return SegmentationSplit(
        arrays["cloud_before"].float(), arrays["labels_before"].long() - 1, counts
    )


def subsample_indices(batch: int, total: int, points: int, generator: torch.Generator) -> Tensor:
    """(batch, min(points, total)) random point indices per cloud, without replacement."""
    keys = torch.rand(batch, total, generator=generator)
    return keys.argsort(dim=1)[:, : min(points, total)]


def _take(clouds: Tensor, labels: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
    return clouds.gather(1, index.unsqueeze(-1).expand(-1, -1, 3)), labels.gather(1, index)


def evaluate_segmentation(
    network: SegmentationNetwork, split: SegmentationSplit, device: str, batch_size: int = 32
) -> dict[str, float]:
    """Validation loss (nats per point) and matched mean IoU (arg-max, mean over scenes)."""
    network.eval()
    losses, ious, weights = [], [], []
    with torch.no_grad():
        for k in range(0, len(split.clouds), batch_size):
            clouds = split.clouds[k : k + batch_size].to(device)
            labels = split.labels[k : k + batch_size].to(device)
            counts = split.counts[k : k + batch_size].to(device)
            probabilities = network(clouds)
            losses.append(float(hungarian_segmentation_loss(probabilities, labels, counts)))
            weights.append(len(clouds))
            ious.append(match_labels(probabilities, labels, counts).mean_iou.cpu())
    iou = torch.cat(ious)
    return {
        "loss": sum(loss * w for loss, w in zip(losses, weights, strict=True)) / sum(weights),
        "mean_iou": float(iou.nanmean()),
    }


#: The best checkpoint has the highest validation mean IoU.
MONITOR = Monitor(
    metric="mean_iou",
    maximise=True,
    rate_column="scenes_per_s",
    best_format="mean IoU {:.4f}",
    epoch_format=(
        "train loss {train_loss:.4f}, val loss {val_loss:.4f}, "
        "mean IoU {val_mean_iou:.4f}{mark} ({scenes_per_s:.1f} scenes/s)"
    ),
)


def train_segmentation(config: SegmentationTrainConfig, command: str | None = None) -> Path:
    """Train (or resume) a segmentation network; return the path of the best checkpoint
    (no suffix)."""
    generator = set_seed(config.seed)
    network_config = config.network_config()
    print(f"loading {config.data} ...", flush=True)
    train = load_segmentation_split(
        config.data, "train", config.max_train, network_config.max_objects
    )
    val_full = load_segmentation_split(
        config.data, "val", config.max_val, network_config.max_objects
    )
    val_index = subsample_indices(
        len(val_full.clouds),
        val_full.clouds.shape[1],
        config.points,
        torch.Generator().manual_seed(config.seed + 1),
    )
    val = SegmentationSplit(*_take(val_full.clouds, val_full.labels, val_index), val_full.counts)
    print(f"train: {len(train.clouds)} scenes; val: {len(val.clouds)} scenes", flush=True)
    network = SegmentationNetwork(network_config).to(config.device)
    optimizer = torch.optim.Adam(network.parameters(), lr=config.lr)

    def batch_loss(batch: Tensor, rows: slice) -> Tensor:
        idx = batch[rows]
        index = subsample_indices(len(batch), train.clouds.shape[1], config.points, generator)
        clouds, labels = _take(train.clouds[idx], train.labels[idx], index[rows])
        return hungarian_segmentation_loss(
            network(clouds.to(config.device)),
            labels.to(config.device),
            train.counts[idx].to(config.device),
        )

    return fit(
        config,
        network,
        optimizer,
        generator,
        command=command,
        samples=len(train.clouds),
        batch_loss=batch_loss,
        validate=lambda: evaluate_segmentation(network, val, config.device),
        save_best=lambda path, provenance: save_point_network(path, network, **provenance),
        monitor=MONITOR,
        grad_clip=config.grad_clip,
    )
