"""``sqpd train repulsion``: learn the balance β of the repulsion module (thesis §3.3).

The trained dynamics network predicts every training scene's after-push poses; scenes whose
prediction penetrates deeper than the tolerance are the ones β can change. On those, the
repulsion runs unrolled and differentiable (``Repulsion`` in training mode), and β descends the
pose loss L_d (eq. 2.5.9, α = 0.1, summed over objects, averaged over scenes) between the
repulsed and the true after-push poses. β starts at 1e-10 as in the thesis. The β with the
lowest validation loss is kept.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from torch import Tensor
from tqdm import tqdm

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.checkpoints import REPULSION_KIND, load_dynamics, save_checkpoint
from sqpd.models.data import (
    SCENE_FIELDS,
    dataset_hash,
    dataset_seed,
    load_split_arrays,
    scenes_from_arrays,
)
from sqpd.models.measurement import PenetrationMeasure
from sqpd.models.poses import yaw_from_quaternion
from sqpd.models.repulsion import Repulsion, RepulsionConfig, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.training.common import append_curve, set_seed

ORIENTATION_WEIGHT = 0.1


@dataclass(frozen=True)
class RepulsionTrainConfig:
    """Settings of a β training run.

    Attributes:
        data: dataset folder. dynamics: dynamics checkpoint (``NAME`` without suffix).
        out: run folder; ``best.*`` is the repulsion checkpoint.
        epochs, batch_size, lr: Adam over β on mini-batches of penetrating scenes.
        max_scenes: at most this many training scenes are predicted (the penetrating ones are
            used).
        train_iterations: repulsion iteration cap while training (unrolled with gradients).
        seed: shuffling seed.
    """

    data: str
    dynamics: str
    out: str
    epochs: int = 3
    batch_size: int = 32
    lr: float = 0.05
    max_scenes: int = 3000
    train_iterations: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.max_scenes < 1:
            raise ValueError("epochs, batch_size and max_scenes must be >= 1")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.train_iterations < 1:
            raise ValueError(f"train_iterations must be >= 1, got {self.train_iterations}")


def pose_loss(predicted: SceneBatch, true_positions: Tensor, true_quaternions: Tensor) -> Tensor:
    """L_d of eq. 2.5.9 per scene: Σ_objects ‖Δt_xy‖² + α (1 − cos Δθ)², shape (B,)."""
    mask = predicted.mask
    position = (predicted.positions[..., :2] - true_positions[..., :2]).square().sum(-1)
    yaw = yaw_from_quaternion(predicted.quaternions) - yaw_from_quaternion(true_quaternions)
    per_object = position + ORIENTATION_WEIGHT * (1 - torch.cos(yaw)).square()
    return (per_object * mask).sum(-1)


def predicted_scenes(
    data: str, split: str, dynamics: str, limit: int
) -> tuple[SceneBatch, Tensor, Tensor]:
    """The dynamics network's after-push scenes of a split (float64), with the true poses."""
    arrays = load_split_arrays(data, split, SCENE_FIELDS)
    arrays = {k: v[:limit] for k, v in arrays.items()}
    before = scenes_from_arrays(arrays, "before")
    after = scenes_from_arrays(arrays, "after")
    model = load_dynamics(dynamics)
    table = torch.full((before.num_scenes,), TABLE_Z, dtype=torch.float64)
    positions, quaternions = model.predict(
        before, arrays["push_start"], arrays["push_direction"], table
    )
    return (
        before.with_poses(positions.double(), quaternions.double()),
        after.positions,
        (after.quaternions),
    )


def _penetrating(scene: SceneBatch, config: RepulsionConfig) -> Tensor:
    """(B,) bool: the scenes repulsion moves (voxel depth beyond its tolerance)."""
    measure = PenetrationMeasure(config.voxel_size, config.distance)
    return measure(scene).scene_max_depth() > config.tolerance


def fit_balance(
    train: tuple[SceneBatch, Tensor, Tensor],
    val: tuple[SceneBatch, Tensor, Tensor],
    config: RepulsionTrainConfig,
    base: RepulsionConfig,
    out: Path | None = None,
) -> tuple[float, dict[str, float]]:
    """Learn β on predicted scenes against the true after-push poses.

    Args:
        train, val: (predicted scenes, true positions (B, N, 3), true quaternions (B, N, 4)).
        config: epochs, batch size, learning rate, iteration cap, seed.
        base: the repulsion settings whose β is learned (starting from ``base.balance``).
        out: folder for ``curves.jsonl``, or None.

    Returns:
        The β with the lowest validation loss, and its validation figures.
    """
    generator = set_seed(config.seed)
    train_scene, train_p, train_q = train
    val_scene, val_p, val_q = val
    module = Repulsion(replace(base, max_iterations=config.train_iterations))
    optimizer = torch.optim.Adam(module.parameters(), lr=config.lr)

    def validate(beta: Tensor) -> dict[str, float]:
        result = repulse(val_scene, base, balance=beta.detach())
        repulsed = val_scene.with_poses(result.positions, result.quaternions)
        loss = pose_loss(repulsed, val_p, val_q).mean()
        none = pose_loss(val_scene, val_p, val_q).mean()
        return {
            "val_loss": float(loss),
            "val_loss_without_repulsion": float(none),
            "val_converged": float(result.converged.double().mean()),
        }

    best = validate(module.balance)
    best_beta = float(module.balance.detach())
    if out is not None:
        append_curve(out, {"epoch": 0, "beta": best_beta, **best})
    print(f"epoch 0: beta {best_beta:.3e}, {best}", flush=True)
    count = train_scene.num_scenes
    for epoch in range(config.epochs):
        module.train()
        order = torch.randperm(count, generator=generator)
        steps = math.ceil(count / config.batch_size)
        total = 0.0
        for k in tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", leave=False):
            idx = order[k * config.batch_size : (k + 1) * config.batch_size]
            batch = train_scene.select(idx)
            result = module(batch)
            loss = pose_loss(
                batch.with_poses(result.positions, result.quaternions), train_p[idx], train_q[idx]
            ).mean()
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            optimizer.step()
            with torch.no_grad():
                module.balance.clamp_(-0.99, 0.99)
            total += float(loss.detach())
        figures = validate(module.balance)
        beta = float(module.balance.detach())
        if out is not None:
            append_curve(
                out, {"epoch": epoch + 1, "beta": beta, "train_loss": total / steps, **figures}
            )
        print(
            f"epoch {epoch + 1}: beta {beta:.4f}, train loss {total / steps:.4e}, {figures}",
            flush=True,
        )
        if figures["val_loss"] < best["val_loss"]:
            best, best_beta = figures, beta
    return best_beta, best


def train_repulsion(config: RepulsionTrainConfig, command: str | None = None) -> Path:
    """Learn β; write ``out/best.{safetensors,json}`` and return its path (no suffix)."""
    out = Path(config.out)
    base = RepulsionConfig()
    train_scene, train_p, train_q = predicted_scenes(
        config.data, "train", config.dynamics, config.max_scenes
    )
    val_scene, val_p, val_q = predicted_scenes(config.data, "val", config.dynamics, 10**9)
    keep, keep_val = _penetrating(train_scene, base), _penetrating(val_scene, base)
    print(
        f"penetrating predictions: train {int(keep.sum())}/{len(keep)}, "
        f"val {int(keep_val.sum())}/{len(keep_val)}",
        flush=True,
    )
    if int(keep.sum()) == 0 or int(keep_val.sum()) == 0:
        raise ValueError("no penetrating predictions to learn β from")
    best_beta, best = fit_balance(
        (train_scene.select(keep), train_p[keep], train_q[keep]),
        (val_scene.select(keep_val), val_p[keep_val], val_q[keep_val]),
        config,
        base,
        out,
    )
    learned = replace(base, balance=best_beta)
    save_checkpoint(
        out / "best",
        {"balance": torch.tensor(best_beta, dtype=torch.float64)},
        kind=REPULSION_KIND,
        architecture={"class": "Repulsion", "config": asdict(learned)},
        data_seed=dataset_seed(config.data),
        data_hash=dataset_hash(config.data),
        command=command,
        metrics={"val": best, "train": asdict(config)},
    )
    return out / "best"
