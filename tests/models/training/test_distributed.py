"""Data-parallel dynamics training under a real ``torchrun`` (2 processes, gloo on loopback)
against one process on the same data and seed: the same curves and weights up to float
rounding (each step sums the two halves' gradients of the same batch); resuming works; only
rank 0 writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sqpd.models.training.distributed import Ranks, share

pytestmark = pytest.mark.slow

SRC = str(Path(__file__).resolve().parents[3] / "src")
TORCHRUN = Path(sys.executable).parent / "torchrun"


def _train(data: Path, out: Path, processes: int, *extra: str) -> str:
    args = ["-m", "sqpd.service.cli", "train", "dynamics", "--data", str(data), "--out",
            str(out), "--epochs", "3", "--batch-size", "16", "--threads", "1", *extra]  # fmt: skip
    if processes == 1:
        command = [sys.executable, *args]
    else:
        command = [str(TORCHRUN), "--standalone", f"--nproc_per_node={processes}", *args]
    env = {**os.environ, "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1",
           "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"}  # fmt: skip
    run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600,
                         check=False)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return run.stdout


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def test_share_splits_a_batch_without_overlap() -> None:
    batch = torch.arange(7)
    parts = [share(batch, Ranks(r, 3)) for r in range(3)]
    assert sorted(torch.cat(parts).tolist()) == list(range(7))
    assert share(batch, Ranks()) is batch


@pytest.mark.skipif(not TORCHRUN.exists(), reason="torchrun is not installed beside python")
def test_two_processes_train_like_one(tiny_dataset: Path, tmp_path: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    _train(tiny_dataset, one, 1)
    _train(tiny_dataset, two, 2, "--stop-after", "2")
    _train(tiny_dataset, two, 2)  # resumes after epoch 2
    curves_one, curves_two = _curves(one), _curves(two)
    assert [c["epoch"] for c in curves_two] == [1, 2, 3]  # rank 0 alone wrote the rows
    for a, b in zip(curves_one, curves_two, strict=True):
        for key in ("train_loss", "val_loss", "val_position_error_cm"):
            assert b[key] == pytest.approx(a[key], rel=1e-4), (a["epoch"], key)
    weights_one = load_file(str(one / "last.safetensors"))
    weights_two = load_file(str(two / "last.safetensors"))
    for key, value in weights_one.items():
        if value.is_floating_point():
            assert torch.allclose(weights_two[key], value, rtol=1e-4, atol=1e-6), key


@pytest.mark.skipif(not TORCHRUN.exists(), reason="torchrun is not installed beside python")
def test_random_draws_per_sample_do_not_depend_on_the_share(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """With input noise (a random draw per sample of each batch) two processes still follow
    one: the batch's noise is drawn as one process draws it and each rank takes its rows (a
    draw of the rank's share alone gave rank 1 rank 0's noise and moved the shuffling)."""
    one, two = tmp_path / "one", tmp_path / "two"
    noise = ("--input-noise", "0.003")
    _train(tiny_dataset, one, 1, *noise)
    _train(tiny_dataset, two, 2, *noise)
    for a, b in zip(_curves(one), _curves(two), strict=True):
        for key in ("train_loss", "val_loss", "val_position_error_cm"):
            assert b[key] == pytest.approx(a[key], rel=1e-4), (a["epoch"], key)
