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

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from tqdm import tqdm

from sqpd.models.checkpoints import save_point_network
from sqpd.models.data import dataset_hash, dataset_seed, load_split_arrays
from sqpd.models.nets.segmentation import (
    SegmentationConfig,
    SegmentationNetwork,
    hungarian_segmentation_loss,
    match_labels,
)
from sqpd.models.training.common import (
    TrainingState,
    append_curve,
    check_common,
    cosine_lr,
    epoch_range,
    load_training_state,
    save_training_state,
    set_seed,
)


@dataclass(frozen=True)
class SegmentationTrainConfig:
    """Settings of a segmentation training run.

    Attributes:
        data: dataset folder (``sqpd data generate``).
        out: run folder (``best.*`` checkpoint, ``last.*`` resumable state, ``curves.jsonl``).
        epochs: total epochs (a resumed run continues up to this number).
        batch_size: clouds per step.
        lr: Adam learning rate; cosine-decayed to ``lr / 20`` over ``epochs``.
        points: points per cloud fed to the network (a seeded random subset of the P points).
        preset: ``"small"`` (:meth:`SegmentationConfig.small`, CPU) or ``"default"`` (official).
        seed: seed of initialisation, shuffling and point subsets.
        device: "cpu" or "cuda".
        stop_after: end this invocation after so many epochs (the run resumes later, with the
            same schedule, up to ``epochs``); None runs to the end.
        max_train: use at most this many training scenes (None: all).
        max_val: validate on at most this many scenes (None: all).
        grad_clip: gradient-norm clip.
    """

    data: str
    out: str
    epochs: int = 30
    batch_size: int = 16
    lr: float = 5e-4
    points: int = 1024
    preset: str = "small"
    seed: int = 0
    device: str = "cpu"
    stop_after: int | None = None
    max_train: int | None = None
    max_val: int | None = None
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        check_common(
            data=self.data, epochs=self.epochs, batch_size=self.batch_size, lr=self.lr,
            points=self.points, preset=self.preset, device=self.device,
            stop_after=self.stop_after, max_train=self.max_train, max_val=self.max_val,
        )  # fmt: skip
        if not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be positive, got {self.grad_clip}")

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


def train_segmentation(config: SegmentationTrainConfig, command: str | None = None) -> Path:
    """Train (or resume) a segmentation network; return the path of the best checkpoint
    (no suffix)."""
    out = Path(config.out)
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
    state = load_training_state(out, network, optimizer, generator) or TrainingState()
    if state.epoch:
        print(
            f"resuming after epoch {state.epoch} (best mean IoU {state.best_metric:.4f} "
            f"at epoch {state.best_epoch})",
            flush=True,
        )
    provenance: dict[str, Any] = {
        "data_seed": dataset_seed(config.data),
        "data_hash": dataset_hash(config.data),
        "command": command,
    }
    n = len(train.clouds)
    steps = math.ceil(n / config.batch_size)
    for epoch in epoch_range(state.epoch, config.epochs, config.stop_after):
        lr = cosine_lr(config.lr, epoch, config.epochs)
        for group in optimizer.param_groups:
            group["lr"] = lr
        network.train()
        order = torch.randperm(n, generator=generator)
        start, total = time.perf_counter(), 0.0
        for k in tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", leave=False):
            idx = order[k * config.batch_size : (k + 1) * config.batch_size]
            index = subsample_indices(len(idx), train.clouds.shape[1], config.points, generator)
            clouds, labels = _take(train.clouds[idx], train.labels[idx], index)
            loss = hungarian_segmentation_loss(
                network(clouds.to(config.device)),
                labels.to(config.device),
                train.counts[idx].to(config.device),
            )
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            nn.utils.clip_grad_norm_(network.parameters(), config.grad_clip)
            optimizer.step()
            total += float(loss.detach())
        seconds = time.perf_counter() - start
        figures = evaluate_segmentation(network, val, config.device)
        state.epoch = epoch + 1
        improved = state.best_epoch < 0 or figures["mean_iou"] > state.best_metric
        if improved:
            state.best_metric, state.best_epoch = figures["mean_iou"], epoch + 1
            save_point_network(
                out / "best",
                network.cpu(),
                metrics={"val": figures, "epoch": epoch + 1, "train": asdict(config)},
                **provenance,
            )
            network.to(config.device)
        save_training_state(out, network, optimizer, state, generator)
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_loss": total / steps,
            "scenes_per_s": n / seconds,
            **{f"val_{k}": v for k, v in figures.items()},
        }
        append_curve(out, row)
        print(
            f"epoch {epoch + 1}: train loss {total / steps:.4f}, val loss {figures['loss']:.4f}, "
            f"mean IoU {figures['mean_iou']:.4f}{' *' if improved else ''} "
            f"({n / seconds:.1f} scenes/s)",
            flush=True,
        )
    return out / "best"
