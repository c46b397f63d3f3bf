"""``sqpd train dynamics``: fit the SQPD-Net dynamics network on ground-truth objects.

Every clean push of the train and val splits is encoded once (spec §1.3–1.5, table-relative
heights) into per-ego inputs and targets held in memory (a few MB), so an epoch is a plain loop
over shuffled tensors. Validation runs every epoch: the loss, and the GT-path position error (cm,
xy) and box yaw error (degrees, modulo symmetry) in the world frame. The checkpoint with the
lowest validation position error is kept as ``best``; ``last`` holds the resumable state.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.checkpoints import load_dynamics, save_dynamics
from sqpd.models.data import SCENE_FIELDS, load_split_arrays, scenes_from_arrays
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_contact import contact_features
from sqpd.models.nets.dynamics_encoding import (
    DynamicsInputs,
    apply_prediction,
    encode_push,
    motion_loss,
    motion_targets,
)
from sqpd.models.scene import SceneBatch
from sqpd.models.training.common import (
    Monitor,
    check_dataset,
    check_device,
    check_schedule,
    fit,
    set_seed,
)


@dataclass(frozen=True)
class DynamicsTrainConfig:
    """Settings of a dynamics training run.

    ``data``, ``out``, ``epochs``, ``device``, ``max_train`` and ``stop_after`` are as for the
    point networks (:class:`~sqpd.models.training.common.PointTrainConfig`).

    Attributes:
        batch_size: egos per step.
        lr: AdamW learning rate; cosine-decayed to ``lr / 20`` over ``epochs``.
        weight_decay: AdamW weight decay.
        seed: seed of initialisation and shuffling.
        length_scale: the network's input length scale (see ``DynamicsConfig``).
        orientation_loss: ``"squared_cosine"`` is eq. 2.5.9 as written, α (1 − cos Δθ)², whose
            gradient vanishes like Δθ³ so that yaw errors of a few degrees are barely trained;
            ``"cosine"`` uses α (1 − cos Δθ), which near zero is α Δθ² / 2.
        orientation_weight: α. With ``"cosine"``, α = 2 r² with r = 5 cm weighs a yaw error
            like the displacement it causes 5 cm from the centre: 0.005.
        contact_features: train a network that reads the contact features
            (:mod:`sqpd.models.nets.dynamics_contact`).
        input_noise: standard deviation (m) of Gaussian noise added to the other objects'
            ego-frame positions in each training batch (0: none); the targets are unchanged,
            so the network learns to tolerate poses that are slightly off, as they are after a
            predicted push or a recognition.
        rollout_weight: weight of a two-step ("pushforward") term: for ``rollout_scenes``
            random pushes that follow another clean push of the same scene, the network
            predicts the earlier push (no gradient), and the later push is trained from that
            predicted state towards the true outcome, so the network learns to correct its own
            errors as in a chained rollout (0: off; needs training scenes of several pushes).
        rollout_scenes: pushes of that term per batch.
        init: a dynamics checkpoint whose weights start the run (fine-tuning; its architecture
            must be this run's), or None for a fresh initialisation.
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
    contact_features: bool = False
    input_noise: float = 0.0
    rollout_weight: float = 0.0
    rollout_scenes: int = 64
    init: str | None = None

    def __post_init__(self) -> None:
        check_schedule(self.epochs, self.batch_size, self.lr)
        if not 0.0 <= self.input_noise < 0.05:
            raise ValueError(f"input_noise must be in [0, 0.05) m, got {self.input_noise}")
        if self.rollout_weight < 0.0 or self.rollout_scenes < 1:
            raise ValueError(
                f"rollout_weight must be >= 0 and rollout_scenes >= 1, got "
                f"{self.rollout_weight} and {self.rollout_scenes}"
            )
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
        push_start, push_direction: (B, 3) the pushes, world frame.
        previous: (B,) long, the record of the same scene's previous push when that push is
            in the split too (so this push starts where it ended), else −1.
    """

    scenes: SceneBatch
    after: SceneBatch
    inputs: DynamicsInputs
    targets: Tensor
    push_start: Tensor
    push_direction: Tensor
    previous: Tensor


def previous_records(scene_index: Tensor, step: Tensor) -> Tensor:
    """(R,) the row of each record's predecessor (same scene, step − 1) among the rows, or −1."""
    rows = {(int(s), int(k)): r for r, (s, k) in enumerate(zip(scene_index, step, strict=True))}
    return torch.tensor(
        [rows.get((int(s), int(k) - 1), -1) for s, k in zip(scene_index, step, strict=True)],
        dtype=torch.long,
    )


def encode_split(data: str | Path, split: str, limit: int | None = None) -> EncodedSplit:
    """Load and encode every clean push of ``split`` (at most ``limit`` scenes)."""
    arrays = load_split_arrays(data, split, (*SCENE_FIELDS, "scene_index", "step"))
    if limit is not None:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    scenes = scenes_from_arrays(arrays, "before")
    after = scenes_from_arrays(arrays, "after")
    start, direction = arrays["push_start"].double(), arrays["push_direction"].double()
    table = torch.full((scenes.num_scenes,), TABLE_Z, dtype=torch.float64)
    inputs = encode_push(scenes, start, direction, table)
    targets = motion_targets(inputs, after.positions, after.quaternions)
    previous = previous_records(arrays["scene_index"], arrays["step"])
    return EncodedSplit(scenes, after, inputs, targets, start, direction, previous)


def pushforward_loss(
    network: DynamicsNetwork, split: EncodedSplit, records: Tensor, config: DynamicsTrainConfig
) -> Tensor:
    """The two-step term of ``config.rollout_weight`` on ``records`` (rows whose ``previous``
    is ≥ 0): the later push trained from the network's prediction of the earlier one."""
    earlier = split.previous[records]
    with torch.no_grad():
        first = encode_push(
            split.scenes.select(earlier), split.push_start[earlier],
            split.push_direction[earlier], TABLE_Z,
        )  # fmt: skip
        delta = network(first.x.to(config.device), first.a.to(config.device)).cpu()
        delta = delta.masked_fill(~first.ego_mask[:, None], 0.0)
        positions, quaternions = apply_prediction(first, delta)
    predicted = split.scenes.select(records).with_poses(positions, quaternions)
    second = encode_push(
        predicted, split.push_start[records], split.push_direction[records], TABLE_Z
    )
    after = split.after.select(records)
    targets = motion_targets(second, after.positions, after.quaternions)
    keep = second.ego_mask
    x, a = second.x[keep].to(config.device), second.a[keep].to(config.device)
    return training_loss(network(x, a), targets[keep].to(config.device), config)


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


def with_position_noise(
    x: Tensor, std: float, generator: torch.Generator, rows: slice = slice(None),
    drawn: int | None = None,
) -> Tensor:  # fmt: skip
    """``x`` (E, 13, M) with N(0, std²) noise (m) on the other objects' ego-frame x, y (rows
    1–2 of the real columns 1..M-1); the ego's own column stays at its origin.

    ``drawn`` rows of noise are drawn (default E) and ``rows`` of them used: a rank's share of
    a batch of ``drawn`` egos gets the noise one process would give those egos."""
    count = x.shape[0] if drawn is None else drawn
    noise = torch.randn(count, 2, x.shape[2], generator=generator, dtype=x.dtype)[rows] * std
    noise = noise.to(x.device)
    noise[:, :, 0] = 0.0
    out = x.clone()
    out[:, 1:3] += noise * (x[:, :1] > 0)
    return out


def training_loss(prediction: Tensor, target: Tensor, config: DynamicsTrainConfig) -> Tensor:
    """Mean over egos of ‖Δp − Δp̂‖² plus the orientation term chosen by ``config``."""
    if config.orientation_loss == "squared_cosine":
        return motion_loss(prediction, target, orientation_weight=config.orientation_weight)
    position = (prediction[:, :2] - target[:, :2]).square().sum(-1)
    orientation = 1.0 - torch.cos(prediction[:, 2] - target[:, 2])
    return (position + config.orientation_weight * orientation).mean()


#: The best checkpoint has the lowest validation position error.
MONITOR = Monitor(
    metric="position_error_cm",
    maximise=False,
    rate_column="samples_per_s",
    best_format="{:.4f} cm",
    epoch_format=(
        "train loss {train_loss:.3e}, val loss {val_loss:.3e}, "
        "position {val_position_error_cm:.3f} cm, yaw {val_orientation_error_deg:.2f} deg{mark} "
        "({samples_per_s:.0f} egos/s)"
    ),
)


def train_dynamics(config: DynamicsTrainConfig, command: str | None = None) -> Path:
    """Train (or resume) a dynamics network; return the path of the best checkpoint (no suffix)."""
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
    network = DynamicsNetwork(
        DynamicsConfig(length_scale=config.length_scale, contact_features=config.contact_features)
    )
    if config.init is not None:
        start = load_dynamics(config.init).network
        if start.config != network.config:
            raise ValueError(
                f"--init {config.init}: its architecture {start.config} is not this run's "
                f"{network.config}"
            )
        network.load_state_dict(start.state_dict())
    network = network.to(config.device)
    optimizer = torch.optim.AdamW(
        network.parameters(), lr=config.lr, weight_decay=config.weight_decay
    )
    # Without noise the contact features of every ego are computed once.
    contact_all = (
        torch.cat([contact_features(x_all[k : k + 4096], a_all[k : k + 4096])
                   for k in range(0, len(x_all), 4096)])
        if config.contact_features and config.input_noise == 0.0
        else None
    )  # fmt: skip

    chained = torch.nonzero(train.previous >= 0).flatten()
    if config.rollout_weight > 0.0 and len(chained) == 0:
        raise ValueError(
            "rollout_weight needs training scenes of several pushes (sqpd data generate "
            "--train-pushes 2 or more)"
        )

    def batch_loss(batch: Tensor, rows: slice) -> Tensor:
        idx = batch[rows]
        x, a = x_all[idx].to(config.device), a_all[idx].to(config.device)
        contact = None if contact_all is None else contact_all[idx].to(config.device)
        if config.input_noise > 0.0:
            x = with_position_noise(x, config.input_noise, generator, rows, len(batch))
        loss = training_loss(network(x, a, contact), y_all[idx].to(config.device), config)
        if config.rollout_weight > 0.0:
            pick = torch.randint(len(chained), (config.rollout_scenes,), generator=generator)
            loss = loss + config.rollout_weight * pushforward_loss(
                network, train, chained[pick], config
            )
        return loss

    return fit(
        config,
        network,
        optimizer,
        generator,
        command=command,
        samples=len(x_all),
        batch_loss=batch_loss,
        validate=lambda: evaluate(network, val, config.device),
        save_best=lambda path, provenance: save_dynamics(
            path, DynamicsModel(network), **provenance
        ),
        monitor=MONITOR,
    )
