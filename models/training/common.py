"""Shared training plumbing: seeds, resumable training state, curves, argument checks, the
point-network trainers' settings and the epoch loop of every network trainer (:func:`fit`).

The resumable state is written like checkpoints, as safetensors + JSON (nothing is pickled):
the model's tensors, the optimiser's per-parameter tensors, and a JSON file with the epoch, the
best validation metric, the optimiser's hyper-parameters and the RNG state, the tensors file's
sha256, and the run's dataset hash and configuration. The two are one atomic pair
(:func:`sqpd.models.file_pairs.write_pair`); a resume refuses a mixed or altered pair, and a
dataset or configuration other than the run was started with (:func:`check_resume`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import Field, asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm import tqdm

from sqpd.client.sim import dataset_format as fmt
from sqpd.models.checkpoints import Provenance
from sqpd.models.data import dataset_hash, dataset_seed
from sqpd.models.file_pairs import PAIR_ID, read_pair_sidecar, write_pair
from sqpd.models.training import distributed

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


#: Configuration entries a resumed invocation may change: where it runs and how long this
#: invocation lasts (the data is compared by its content hash, not its path).
RESUMABLE_CHANGES = frozenset({"out", "device", "stop_after", "data"})


def save_training_state(
    folder: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    state: TrainingState,
    generator: torch.Generator,
    run: Mapping[str, Any] | None = None,
) -> None:
    """Write ``folder/last.safetensors`` and ``folder/last.json`` as one atomic pair.

    ``run`` (``{"data_hash": ..., "config": {...}}``) is recorded for :func:`check_resume`.
    """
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
    if run is not None:
        meta["run"] = {"data_hash": run.get("data_hash"), "config": dict(run.get("config") or {})}

    def write_tensors(target: Path, pair_id: str) -> None:
        save_file(tensors, str(target), metadata={PAIR_ID: pair_id})

    def sidecar(written: Path, pair_id: str) -> dict[str, Any]:
        return {**meta, "tensors_sha256": fmt.file_sha256(written)}

    write_pair(folder / "last.safetensors", folder / "last.json", write_tensors, sidecar)


def _parse_state(path: Path) -> dict[str, Any]:
    try:
        meta: dict[str, Any] = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: corrupted training state (not JSON: {exc})") from exc
    if meta.get("version") != STATE_VERSION:
        raise ValueError(f"{path}: unsupported training state version {meta.get('version')}")
    return meta


def check_resume(meta: Mapping[str, Any], run: Mapping[str, Any], where: Path) -> None:
    """Refuse to resume a run on another dataset or configuration than it was started with.

    ``meta`` is the saved state's JSON, ``run`` this invocation's ``{"data_hash", "config"}``.
    States saved before runs were recorded carry no ``run`` and are not checked.

    Raises:
        ValueError: naming the dataset hashes or every configuration entry that differs.
    """
    saved = meta.get("run")
    if not isinstance(saved, Mapping):
        return
    if saved.get("data_hash") != run.get("data_hash"):
        raise ValueError(
            f"{where}: the run was started on dataset {str(saved.get('data_hash'))[:12]}…, "
            f"this data is {str(run.get('data_hash'))[:12]}…: resume on the same data or "
            "use another --out"
        )
    before, now = dict(saved.get("config") or {}), dict(run.get("config") or {})
    keys = sorted((set(before) | set(now)) - RESUMABLE_CHANGES)
    changed = [f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in keys
               if before.get(k) != now.get(k)]  # fmt: skip
    if changed:
        raise ValueError(
            f"{where}: the run was started with another configuration ({'; '.join(changed)}): "
            "resume with the same settings or use another --out"
        )


def load_training_state(
    folder: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    run: Mapping[str, Any] | None = None,
) -> TrainingState | None:
    """Restore a run saved by :func:`save_training_state`; None when there is none.

    Raises:
        ValueError: the pair is mixed or its tensors altered (sha256), or (with ``run``) the
            run was started on another dataset or configuration (:func:`check_resume`).
    """
    tensor_path, meta_path = folder / "last.safetensors", folder / "last.json"
    if not (tensor_path.exists() and meta_path.exists()):
        return None
    meta = read_pair_sidecar(tensor_path, meta_path, _parse_state)
    expected = meta.get("tensors_sha256")
    if expected is not None and expected != fmt.file_sha256(tensor_path):
        raise ValueError(
            f"{tensor_path}: corrupted training state: sha256 differs from {meta_path}"
        )
    if run is not None:
        check_resume(meta, run, meta_path)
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


def check_schedule(epochs: int, batch_size: int, lr: float) -> None:
    """``epochs`` and ``batch_size`` must be >= 1 and ``lr`` positive (raises ValueError)."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not lr > 0:
        raise ValueError(f"lr must be positive, got {lr}")


def check_positive(name: str, value: float) -> None:
    """``value`` must be positive (raises ValueError naming it)."""
    if not value > 0:
        raise ValueError(f"{name} must be positive, got {value}")


PRESETS = ("small", "default")


@dataclass(frozen=True)
class PointTrainConfig:
    """Settings shared by the segmentation and recognition trainers (their configs add theirs).

    Attributes:
        data: dataset folder (``sqpd data generate``).
        out: run folder (``best.*`` checkpoint, ``last.*`` resumable state, ``curves.jsonl``).
        epochs: total epochs (a resumed run continues up to this number).
        batch_size: clouds (segmentation) or objects (recognition) per step.
        lr: Adam learning rate; cosine-decayed to ``lr / 20`` over ``epochs``.
        points: points per cloud fed to the network (a seeded random subset).
        preset: ``"small"`` (the network config's ``small()``, CPU) or ``"default"`` (official).
        seed: seed of initialisation, shuffling and point subsets.
        device: "cpu" or "cuda".
        stop_after: end this invocation after so many epochs (the run resumes later, with the
            same schedule, up to ``epochs``); None runs to the end.
        max_train: use at most this many training scenes (None: all).
        max_val: validate on at most this many scenes (None: all).

    The defaults of ``batch_size`` and ``points`` are the segmentation trainer's;
    ``RecognitionTrainConfig`` sets its own.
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

    def __post_init__(self) -> None:
        check_schedule(self.epochs, self.batch_size, self.lr)
        if self.points < 16:
            raise ValueError(f"points must be >= 16, got {self.points}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        check_device(self.device)
        for name in ("stop_after", "max_train", "max_val"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be >= 1 or None, got {value}")
        check_dataset(self.data)


def cosine_lr(base: float, epoch: int, epochs: int) -> float:
    """Learning rate of ``epoch`` (0-based): cosine decay from ``base`` to ``base / 20``."""
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / epochs)))


def epoch_range(epoch: int, epochs: int, stop_after: int | None) -> range:
    """The epochs (0-based) this invocation runs: from ``epoch`` up to ``epochs`` or
    ``stop_after`` more."""
    last = epochs if stop_after is None else min(epochs, epoch + stop_after)
    return range(epoch, last)


def data_provenance(data: str, command: str | None) -> Provenance:
    """What a checkpoint trained on dataset ``data`` by ``command`` records of its origin."""
    return {"data_seed": dataset_seed(data), "data_hash": dataset_hash(data), "command": command}


class RunConfig(Protocol):
    """The settings :func:`fit` reads; every trainer's config (a dataclass) has them."""

    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]

    @property
    def data(self) -> str: ...
    @property
    def out(self) -> str: ...
    @property
    def epochs(self) -> int: ...
    @property
    def batch_size(self) -> int: ...
    @property
    def lr(self) -> float: ...
    @property
    def device(self) -> str: ...
    @property
    def stop_after(self) -> int | None: ...


@dataclass(frozen=True)
class Monitor:
    """How a trainer picks its ``best`` checkpoint and reports its epochs (see :func:`fit`).

    Attributes:
        metric: the validation figure that selects ``best``.
        maximise: True when a higher ``metric`` is better (the first epoch is always kept);
            False when a lower one is.
        rate_column: the throughput's column (samples per second) in ``curves.jsonl``.
        best_format: the best figure in the resume line, a :meth:`str.format` template of it.
        epoch_format: the epoch line after ``epoch E:``, a :meth:`str.format` template of the
            epoch's ``curves.jsonl`` row (``train_loss``, ``val_<figure>``, ``rate_column``)
            and ``mark`` (``" *"`` when the epoch is the new best, else ``""``).
    """

    metric: str
    maximise: bool
    rate_column: str
    best_format: str
    epoch_format: str

    def improves(self, value: float, state: TrainingState) -> bool:
        """Whether ``value`` of the monitored figure beats the best of ``state`` so far."""
        if self.maximise:
            return state.best_epoch < 0 or value > state.best_metric
        return value < state.best_metric


def fit(
    config: RunConfig,
    network: nn.Module,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    *,
    command: str | None,
    samples: int,
    batch_loss: Callable[[Tensor, slice], Tensor],
    validate: Callable[[], dict[str, float]],
    save_best: Callable[[Path, Provenance], object],
    monitor: Monitor,
    grad_clip: float | None = None,
) -> Path:
    """Run (or resume) the epochs of a training run; return the best checkpoint's path
    (``out/best``, no suffix).

    The run resumes from ``out/last.*`` when it is there. Each epoch of
    :func:`epoch_range` sets the :func:`cosine_lr` learning rate, steps once per batch of a
    shuffled pass over the ``samples`` training samples (``batch_loss(batch, rows)``: the mean
    loss of the samples ``batch[rows]``, where ``batch`` holds the batch's sample indices and
    ``rows`` is all of them in one process; the gradient norm clipped to ``grad_clip`` when
    given), then calls ``validate``.
    When the monitored figure improves, ``save_best(out / "best", provenance)`` writes the
    checkpoint, with the network on the CPU and the provenance of :func:`data_provenance` with
    ``metrics = {"val": figures, "epoch": E, "train": asdict(config)}``. Every epoch then saves
    the resumable state, appends a row to ``curves.jsonl`` and prints a line (`` *`` marks a
    new best).

    Under ``torchrun`` every process takes its rows of each batch and the gradients are summed
    before the step (:mod:`sqpd.models.training.distributed`); ``batch_loss`` draws any
    per-sample random numbers for the whole batch and uses its rows, as one process does.
    Rank 0 writes the files.
    """
    out = Path(config.out)
    ranks = distributed.join(config.device)
    origin, settings = data_provenance(config.data, command), asdict(config)
    run = {"data_hash": origin.get("data_hash"), "config": json.loads(json.dumps(settings))}
    state = load_training_state(out, network, optimizer, generator, run) or TrainingState()
    if state.epoch and ranks.main:
        print(
            f"resuming after epoch {state.epoch} "
            f"(best {monitor.best_format.format(state.best_metric)} at epoch {state.best_epoch})",
            flush=True,
        )
    steps, rows = math.ceil(samples / config.batch_size), distributed.rows(ranks)
    for epoch in epoch_range(state.epoch, config.epochs, config.stop_after):
        lr = cosine_lr(config.lr, epoch, config.epochs)
        for group in optimizer.param_groups:
            group["lr"] = lr
        network.train()
        order = distributed.same_order(torch.randperm(samples, generator=generator), ranks)
        start, total = time.perf_counter(), 0.0
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", leave=False,
                   disable=not ranks.main)  # fmt: skip
        for k in bar:
            batch = order[k * config.batch_size : (k + 1) * config.batch_size]
            mine = len(batch[rows])
            optimizer.zero_grad(set_to_none=True)
            loss = torch.zeros(()) if mine == 0 else batch_loss(batch, rows)
            if ranks.world > 1:  # this rank's part of the batch mean
                loss = loss * (mine / len(batch))
            if loss.requires_grad:
                torch.autograd.backward(loss)
            distributed.sum_gradients(network, ranks)
            if grad_clip is not None:
                nn.utils.clip_grad_norm_(network.parameters(), grad_clip)
            optimizer.step()
            total += distributed.sum_value(float(loss.detach()), ranks)
        rate = samples / (time.perf_counter() - start)
        figures = validate()
        state.epoch = epoch + 1
        improved = monitor.improves(figures[monitor.metric], state)
        if improved:
            state.best_metric, state.best_epoch = figures[monitor.metric], epoch + 1
        if not ranks.main:  # rank 0 writes the files
            continue
        if improved:
            network.cpu()
            metrics = {"val": figures, "epoch": epoch + 1, "train": settings}
            save_best(out / "best", {**origin, "metrics": metrics})
            network.to(config.device)
        save_training_state(out, network, optimizer, state, generator, run)
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "lr": lr,
            "train_loss": total / steps,
            monitor.rate_column: rate,
            **{f"val_{k}": v for k, v in figures.items()},
        }
        append_curve(out, row)
        mark = " *" if improved else ""
        print(f"epoch {epoch + 1}: {monitor.epoch_format.format(**row, mark=mark)}", flush=True)
    return out / "best"
