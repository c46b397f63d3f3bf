"""Checkpoint pairs and the resumable ``last.*`` under crashes: a process killed between the two
renames (the crash hook) or at random times while it saves leaves the previous version, the new
one whole, or a clear error, never a mix; a resume checks the dataset and configuration."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from sqpd.models.checkpoints import read_sidecar, read_tensors, save_checkpoint
from sqpd.models.file_pairs import CRASH_ENV, MixedPairError, pending_folders
from sqpd.models.training.common import (
    TrainingState,
    load_training_state,
    save_training_state,
)

pytestmark = pytest.mark.timeout(300)

#: A child process saving checkpoint ``NAME`` as versions FIRST, FIRST+1, ... (each version's
#: tensors hold its number, its sidecar records it), forever or COUNT times.
_SAVER = textwrap.dedent(
    """
    import sys, torch
    from sqpd.models.checkpoints import save_checkpoint
    path, first, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    print("ready", flush=True)
    version = first
    while count < 0 or version < first + count:
        save_checkpoint(path, {"w": torch.full((256, 256), float(version))}, kind="test",
                        architecture={"class": "T"}, metrics={"version": version})
        version += 1
    """
)


def _save(path: Path, version: int) -> None:
    save_checkpoint(path, {"w": torch.full((256, 256), float(version))}, kind="test",
                    architecture={"class": "T"}, metrics={"version": version})  # fmt: skip


def _child(path: Path, first: int, count: int, crash: bool = False) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    if crash:
        env[CRASH_ENV] = "between-renames"
    return subprocess.Popen(
        [sys.executable, "-c", _SAVER, str(path), str(first), str(count)],
        env=env, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip


def _loaded_version(path: Path) -> int:
    """The version a reader gets; fails the test on a mix."""
    sidecar = read_sidecar(path)
    tensors = read_tensors(path)
    values = torch.unique(tensors["w"]).tolist()
    assert len(values) == 1
    assert values[0] == sidecar["metrics"]["version"], "a mixed pair was loaded"
    return int(values[0])


def test_a_crash_between_the_renames_loads_the_new_pair_whole_or_fails_clearly(
    tmp_path: Path,
) -> None:
    path = tmp_path / "best"
    _save(path, 1)
    child = _child(path, 2, 1, crash=True)
    child.wait(60)
    assert child.returncode == -signal.SIGKILL
    assert pending_folders(path.with_suffix(".safetensors"))  # the new sidecar is still there
    # The new tensors are in place, the old sidecar too: the reader takes the pending sidecar.
    assert _loaded_version(path) == 2
    # Without the pending folder the pair is mixed: a clear error, never the mix.
    for folder in pending_folders(path.with_suffix(".safetensors")):
        for item in folder.iterdir():
            item.unlink()
        folder.rmdir()
    with pytest.raises(MixedPairError, match="different saves"):
        read_sidecar(path)
    # The next save repairs the pair.
    _save(path, 3)
    assert _loaded_version(path) == 3
    assert not pending_folders(path.with_suffix(".safetensors"))


def test_killed_at_random_times_while_saving_never_leaves_a_mix(tmp_path: Path) -> None:
    path = tmp_path / "best"
    _save(path, 0)
    rng = random.Random(15)
    seen = set()
    for round_ in range(5):
        child = _child(path, 1000 * (round_ + 1), -1)
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.05, 0.6))
        child.send_signal(signal.SIGKILL)
        child.wait(30)
        seen.add(_loaded_version(path))
    assert len(seen) >= 2  # the saves did progress between the kills


def _run(data_hash: str, **config: object) -> dict[str, object]:
    return {"data_hash": data_hash, "config": {"lr": 1e-3, "epochs": 4, "stop_after": 1, **config}}


def _state() -> tuple[torch.nn.Linear, torch.optim.Optimizer, torch.Generator]:
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    return model, optimizer, torch.Generator().manual_seed(1)


def test_resume_checks_the_dataset_and_configuration_it_was_started_with(tmp_path: Path) -> None:
    model, optimizer, generator = _state()
    save_training_state(tmp_path, model, optimizer, TrainingState(2, 0.5, 1), generator,
                        _run("aaaa"))  # fmt: skip
    # Another invocation of the same run may change how long it runs and where.
    resumed = load_training_state(
        tmp_path, model, optimizer, generator, _run("aaaa", stop_after=3, device="cuda")
    )
    assert resumed == TrainingState(2, 0.5, 1)
    with pytest.raises(ValueError, match="started on dataset aaaa"):
        load_training_state(tmp_path, model, optimizer, generator, _run("bbbb"))
    with pytest.raises(ValueError, match=r"lr: 0\.001 -> 0\.01"):
        load_training_state(tmp_path, model, optimizer, generator, _run("aaaa", lr=1e-2))
    # An altered tensors file is refused by its sha256.
    tensors = tmp_path / "last.safetensors"
    data = bytearray(tensors.read_bytes())
    data[-1] ^= 0xFF
    tensors.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        load_training_state(tmp_path, model, optimizer, generator, _run("aaaa"))


_LAST_SAVER = textwrap.dedent(
    """
    import sys, torch
    from pathlib import Path
    from sqpd.models.training.common import TrainingState, save_training_state
    model = torch.nn.Linear(3, 2)
    torch.nn.init.constant_(model.weight, 7.0)
    optimizer = torch.optim.Adam(model.parameters())
    save_training_state(Path(sys.argv[1]), model, optimizer, TrainingState(7, 0.1, 7),
                        torch.Generator(), {"data_hash": "aaaa", "config": {}})
    """
)


def test_a_crash_while_saving_last_resumes_one_whole_epoch(tmp_path: Path) -> None:
    model, optimizer, generator = _state()
    save_training_state(tmp_path, model, optimizer, TrainingState(6, 0.2, 6), generator,
                        {"data_hash": "aaaa", "config": {}})  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), CRASH_ENV: "between-renames"}
    child = subprocess.run([sys.executable, "-c", _LAST_SAVER, str(tmp_path)], env=env, timeout=60)
    assert child.returncode == -signal.SIGKILL
    run = {"data_hash": "aaaa", "config": {}}
    state = load_training_state(tmp_path, model, optimizer, generator, run)
    assert state == TrainingState(7, 0.1, 7)  # epoch 7's metadata with epoch 7's weights
    assert torch.equal(model.weight.detach(), torch.full((2, 3), 7.0))
