"""``sqpd train dynamics``: fit the SQPD-Net dynamics network on ground-truth objects.

Every clean push of the train and val splits is encoded once (spec §1.3–1.5, table-relative
heights) into per-ego inputs and targets held in memory (a few MB), so an epoch is a plain loop
over shuffled tensors. Validation runs every epoch: the loss, and the GT-path position error (cm,
xy) and box yaw error (degrees, modulo symmetry) in the world frame. The checkpoint with the
lowest validation position error is kept as ``best``; ``last`` holds the resumable state.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.checkpoints import save_dynamics
from sqpd.models.data import (
    SCENE_FIELDS,
    dataset_hash,
    dataset_seed,
    load_split_arrays,
    scenes_from_arrays,
)
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import (
    DynamicsInputs,
    apply_prediction,
    encode_push,
    motion_loss,
    motion_targets,
)
from sqpd.models.scene import SceneBatch
from sqpd.models.training.common import (
    TrainingState,
    append_curve,
    check_dataset,
    check_device,
    cosine_lr,
    epoch_range,
    load_training_state,
    save_training_state,
    set_seed,
)


@dataclass(frozen=True)
class DynamicsTrainConfig:
    """Settings of a dynamics training run.

    Attributes:
        data: dataset folder (``sqpd data generate``).
        out: run folder (``best.*`` checkpoint, ``last.*`` resumable state, ``curves.jsonl``).
        epochs: total epochs (a resumed run continues up to this number).
        batch_size: egos per step.
        lr: Adam learning rate; cosine-decayed to ``lr / 20`` over ``epochs``.
        weight_decay: AdamW weight decay.
        seed: seed of initialisation and shuffling.
        device: "cpu" or "cuda".
        max_train: use at most this many training scenes (None: all).
        length_scale: the network's input length scale (see ``DynamicsConfig``).
        orientation_loss: ``"squared_cosine"`` is eq. 2.5.9 as written, α (1 − cos Δθ)², whose
            gradient vanishes like Δθ³ so that yaw errors of a few degrees are barely trained;
            ``"cosine"`` uses α (1 − cos Δθ), which near zero is α Δθ² / 2.
        orientation_weight: α. With ``"cosine"``, α = 2 r² with r = 5 cm weighs a yaw error
            like the displacement it causes 5 cm from the centre: 0.005.
        stop_after: end this invocation after so many epochs (the run resumes later, with the
            same schedule, up to ``epochs``); None runs to the end.
    """

    data: str
    out: str
    epochs: int = 60
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-5
    seed: int = 0
    device: str = "cpu"
    max_train: int | None = None
    stop_after: int | None = None
    length_scale: float = 10.0
    orientation_loss: str = "cosine"
    orientation_weight: float = 0.005

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        check_device(self.device)
        if self.orientation_loss not in ("squared_cosine", "cosine"):
            raise ValueError(
                f"orientation_loss must be 'squared_cosine' or 'cosine', got "
                f"{self.orientation_loss!r}"
            )
        check_dataset(self.data)


@dataclass(frozen=True)
class EncodedSplit:
    """A split encoded for the dynamics network.

    Attributes:
        scenes: the before-push scenes (float64). after: the true after-push scenes.
        inputs: the encoding of every scene (ego e = b·N + i).
        targets: (E, 3) ego-frame (Δx, Δy, Δθ) targets.
    """

    scenes: SceneBatch
    after: SceneBatch
    inputs: DynamicsInputs
    targets: Tensor


def encode_split(data: str | Path, split: str, limit: int | None = None) -> EncodedSplit:
    """Load and encode every clean push of ``split`` (at most ``limit`` scenes)."""
    arrays = load_split_arrays(data, split, SCENE_FIELDS)
    if limit is not None:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    scenes = scenes_from_arrays(arrays, "before")
    after = scenes_from_arrays(arrays, "after")
    table = torch.full((scenes.num_scenes,), TABLE_Z, dtype=torch.float64)
    inputs = encode_push(scenes, arrays["push_start"], arrays["push_direction"], table)
    targets = motion_targets(inputs, after.positions, after.quaternions)
    return EncodedSplit(scenes, after, inputs, targets)


def evaluate(network: DynamicsNetwork, split: EncodedSplit, device: str) -> dict[str, float]:
    """Validation loss and GT-path errors of ``network`` on an encoded split."""
    network.eval()
    with torch.no_grad():
        x, a = split.inputs.x.to(device), split.inputs.a.to(device)
        delta = torch.cat(
            [network(x[k : k + 4096], a[k : k + 4096]) for k in range(0, len(x), 4096)]
        )
        delta = delta.cpu().masked_fill(~split.inputs.ego_mask[:, None], 0.0)
    loss = motion_loss(delta, split.targets, split.inputs.ego_mask)
    positions, quaternions = apply_prediction(split.inputs, delta)
    mask = split.scenes.mask
    position = metrics.scene_mean(metrics.position_error(positions, split.after.positions, mask))
    yaw = metrics.scene_mean(
        metrics.orientation_error(
            quaternions, split.after.quaternions, split.scenes.sizes, split.scenes.exponents, mask
        )
    )
    return {
        "loss": float(loss),
        "position_error_cm": float(position.nanmean()),
        "orientation_error_deg": float(yaw.nanmean()),
    }


def training_loss(prediction: Tensor, target: Tensor, config: DynamicsTrainConfig) -> Tensor:
    """Mean over egos of ‖Δp − Δp̂‖² plus the orientation term chosen by ``config``."""
    if config.orientation_loss == "squared_cosine":
        return motion_loss(prediction, target, orientation_weight=config.orientation_weight)
    position = (prediction[:, :2] - target[:, :2]).square().sum(-1)
    orientation = 1.0 - torch.cos(prediction[:, 2] - target[:, 2])
    return (position + config.orientation_weight * orientation).mean()


def train_dynamics(config: DynamicsTrainConfig, command: str | None = None) -> Path:
    """Train (or resume) a dynamics network; return the path of the best checkpoint (no suffix)."""
    out = Path(config.out)
    generator = set_seed(config.seed)
    print(f"encoding {config.data} ...", flush=True)
    train = encode_split(config.data, "train", config.max_train)
    val = encode_split(config.data, "val")
    keep = train.inputs.ego_mask
    x_all, a_all, y_all = train.inputs.x[keep], train.inputs.a[keep], train.targets[keep]
    print(
        f"train: {train.scenes.num_scenes} scenes, {len(x_all)} egos; "
        f"val: {val.scenes.num_scenes} scenes",
        flush=True,
    )
    network = DynamicsNetwork(DynamicsConfig(length_scale=config.length_scale))
    network = network.to(config.device)
    optimizer = torch.optim.AdamW(
        network.parameters(), lr=config.lr, weight_decay=config.weight_decay
    )
    state = load_training_state(out, network, optimizer, generator) or TrainingState()
    if state.epoch:
        print(
            f"resuming after epoch {state.epoch} (best {state.best_metric:.4f} cm "
            f"at epoch {state.best_epoch})",
            flush=True,
        )
    provenance = {
        "data_seed": dataset_seed(config.data),
        "data_hash": dataset_hash(config.data),
        "command": command,
    }
    steps = math.ceil(len(x_all) / config.batch_size)
    for epoch in epoch_range(state.epoch, config.epochs, config.stop_after):
        lr = cosine_lr(config.lr, epoch, config.epochs)
        for group in optimizer.param_groups:
            group["lr"] = lr
        network.train()
        order = torch.randperm(len(x_all), generator=generator)
        start, total = time.perf_counter(), 0.0
        for k in tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", leave=False):
            idx = order[k * config.batch_size : (k + 1) * config.batch_size]
            x, a = x_all[idx].to(config.device), a_all[idx].to(config.device)
            loss = training_loss(network(x, a), y_all[idx].to(config.device), config)
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            optimizer.step()
            total += float(loss.detach())
        seconds = time.perf_counter() - start
        figures = evaluate(network, val, config.device)
        state.epoch = epoch + 1
        improved = figures["position_error_cm"] < state.best_metric
        if improved:
            state.best_metric, state.best_epoch = figures["position_error_cm"], epoch + 1
            save_dynamics(
                out / "best",
                DynamicsModel(network.cpu()),
                metrics={"val": figures, "epoch": epoch + 1, "train": asdict(config)},
                **provenance,  # type: ignore[arg-type]
            )
            network.to(config.device)
        save_training_state(out, network, optimizer, state, generator)
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_loss": total / steps,
            "samples_per_s": len(x_all) / seconds,
            **{f"val_{k}": v for k, v in figures.items()},
        }
        append_curve(out, row)
        print(
            f"epoch {epoch + 1}: train loss {total / steps:.3e}, val loss "
            f"{figures['loss']:.3e}, position {figures['position_error_cm']:.3f} cm, "
            f"yaw {figures['orientation_error_deg']:.2f} deg{' *' if improved else ''} "
            f"({len(x_all) / seconds:.0f} egos/s)",
            flush=True,
        )
    return out / "best"
