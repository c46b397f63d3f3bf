"""Shared training plumbing: seeds, resumable training state, curves, argument checks.

The resumable state is written like checkpoints, as safetensors + JSON (nothing is pickled):
the model's tensors, the optimiser's per-parameter tensors, and a JSON file with the epoch, the
best validation metric, the optimiser's hyper-parameters and the RNG state.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from sqpd.client.sim import dataset_format as fmt

STATE_VERSION = 1


def set_seed(seed: int) -> torch.Generator:
    """Seed torch (initialisation); return a generator seeded the same way for shuffling.

    Everything else in the project takes explicit generators, so no global numpy or Python
    random state is involved.
    """
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


@dataclass
class TrainingState:
    """Where a run stands: its epoch, the best validation metric so far and when it was seen."""

    epoch: int = 0
    best_metric: float = float("inf")
    best_epoch: int = -1


def save_training_state(
    folder: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainingState,
    generator: torch.Generator,
) -> None:
    """Write ``folder/last.safetensors`` and ``folder/last.json`` (atomically)."""
    folder.mkdir(parents=True, exist_ok=True)
    tensors: dict[str, Tensor] = {
        f"model.{k}": v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()
    }
    opt = optimizer.state_dict()
    for index, entry in opt["state"].items():
        for key, value in entry.items():
            if isinstance(value, Tensor):
                tensors[f"optim.{index}.{key}"] = value.detach().cpu().contiguous().clone()
    tensors["rng.torch"] = generator.get_state()
    meta = {
        "version": STATE_VERSION,
        "epoch": state.epoch,
        "best_metric": state.best_metric,
        "best_epoch": state.best_epoch,
        "param_groups": opt["param_groups"],
        "optim_scalars": {
            str(i): {k: v for k, v in e.items() if not isinstance(v, Tensor)}
            for i, e in opt["state"].items()
        },
    }
    tmp = folder / "last.safetensors.tmp"
    save_file(tensors, str(tmp))
    os.replace(tmp, folder / "last.safetensors")
    tmp_json = folder / "last.json.tmp"
    tmp_json.write_text(json.dumps(meta, indent=1))
    os.replace(tmp_json, folder / "last.json")


def load_training_state(
    folder: Path, model: nn.Module, optimizer: torch.optim.Optimizer, generator: torch.Generator
) -> TrainingState | None:
    """Restore a run saved by :func:`save_training_state`; None when there is none."""
    tensor_path, meta_path = folder / "last.safetensors", folder / "last.json"
    if not (tensor_path.exists() and meta_path.exists()):
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("version") != STATE_VERSION:
        raise ValueError(f"{meta_path}: unsupported training state version {meta.get('version')}")
    tensors = load_file(str(tensor_path))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, index, key = name.split(".", 2)
            state.setdefault(int(index), {})[key] = value
    for index, scalars in meta["optim_scalars"].items():
        state.setdefault(int(index), {}).update(scalars)
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    generator.set_state(tensors["rng.torch"])
    return TrainingState(meta["epoch"], meta["best_metric"], meta["best_epoch"])


def append_curve(folder: Path, row: Mapping[str, Any]) -> None:
    """Append one JSON line of training/validation figures to ``folder/curves.jsonl``."""
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / "curves.jsonl").open("a") as f:
        f.write(json.dumps(dict(row)) + "\n")


def check_device(device: str) -> None:
    """``device`` must be "cpu", or "cuda" with a GPU present (raises ValueError)."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for but torch sees no GPU")


def check_dataset(data: str) -> None:
    """``data`` must hold a dataset made by ``sqpd data generate`` (raises ValueError)."""
    if not (Path(data) / fmt.MANIFEST).exists():
        raise ValueError(f"data: no dataset at {data} (run `sqpd data generate`)")


PRESETS = ("small", "default")


def check_common(
    *,
    data: str,
    epochs: int,
    batch_size: int,
    lr: float,
    points: int,
    preset: str,
    device: str,
    stop_after: int | None,
    max_train: int | None,
    max_val: int | None,
) -> None:
    """Validate the settings shared by the point-network trainers (raises ValueError)."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not lr > 0:
        raise ValueError(f"lr must be positive, got {lr}")
    if points < 16:
        raise ValueError(f"points must be >= 16, got {points}")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {preset!r}")
    check_device(device)
    for name, value in (("stop_after", stop_after), ("max_train", max_train), ("max_val", max_val)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1 or None, got {value}")
    check_dataset(data)


def cosine_lr(base: float, epoch: int, epochs: int) -> float:
    """Learning rate of ``epoch`` (0-based): cosine decay from ``base`` to ``base / 20``."""
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / epochs)))


def epoch_range(epoch: int, epochs: int, stop_after: int | None) -> range:
    """The epochs (0-based) this invocation runs: from ``epoch`` up to ``epochs`` or
    ``stop_after`` more."""
    last = epochs if stop_after is None else min(epochs, epoch + stop_after)
    return range(epoch, last)
