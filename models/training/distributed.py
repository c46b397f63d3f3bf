"""Data-parallel training under ``torchrun`` (``torchrun --standalone --nproc_per_node=N -m
sqpd.service.cli train ...``): every process holds the whole network, takes every N-th sample of
each batch, and the gradients are summed over the processes before each step, so that a step
sees the same batch, and the same gradient up to float rounding, as one process would. A
trainer's per-sample random draws (point subsets, input noise) are drawn for the whole batch
on every rank and cut to the rank's rows (:func:`rows`), so that every generator stays where
one process's would be; drawing for the share alone gave rank 1 rank 0's draws.

Float32 rounding is not the same: the summed gradient differs from one process's in its last
bits, and early in a run Adam carries such differences onto a visibly different curve (a
float64 run of one process and of two shares gives the same curve). Over a full run they
land within 2 % of each other: ``python bench/torchrun_parity.py``.

Without ``torchrun`` (no ``WORLD_SIZE`` in the environment, or 1) nothing here does anything and
training runs as a single process. Backend: ``gloo`` on CPU, ``nccl`` on CUDA. Only rank 0
writes checkpoints, the resumable state and the curves; every rank resumes from them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this process writes the files (rank 0)."""
        return self.rank == 0


def join(device: str) -> Ranks:
    """The ranks from ``torchrun``'s environment, joining the process group once (``gloo`` on
    CPU, ``nccl`` for a CUDA ``device``); ``Ranks()`` outside ``torchrun``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return Ranks(dist.get_rank(), dist.get_world_size())


def same_order(order: Tensor, ranks: Ranks) -> Tensor:
    """``order`` (samples,) as rank 0 drew it, on every rank (the ranks' generators may part:
    batch-sized random draws differ with the share of the batch)."""
    if ranks.world > 1:
        dist.broadcast(order, 0)
    return order


def rows(ranks: Ranks) -> slice:
    """This rank's rows of a batch: every ``world``-th, from ``rank`` (all in one process)."""
    return slice(None) if ranks.world == 1 else slice(ranks.rank, None, ranks.world)


def share(batch: Tensor, ranks: Ranks) -> Tensor:
    """This rank's samples of ``batch`` (sample indices): ``batch[rows(ranks)]``."""
    return batch if ranks.world == 1 else batch[rows(ranks)]


def sum_gradients(network: nn.Module, ranks: Ranks) -> None:
    """Sum every parameter's gradient over the ranks (a rank without samples adds zeros)."""
    if ranks.world == 1:
        return
    for parameter in network.parameters():
        if not parameter.requires_grad:
            continue
        if parameter.grad is None:
            parameter.grad = torch.zeros_like(parameter)
        dist.all_reduce(parameter.grad)


def sum_value(value: float, ranks: Ranks) -> float:
    """``value`` summed over the ranks."""
    if ranks.world == 1:
        return value
    total = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(total)
    return float(total)


__all__ = ["Ranks", "join", "rows", "same_order", "share", "sum_gradients", "sum_value"]
