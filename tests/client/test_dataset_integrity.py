"""Dataset integrity on read: shard hashes checked once per process (and by ``sqpd data
verify``), manifest entries kept inside the dataset folder, and ``sqpd data generate`` killed at
random times leaves an unfinished dataset that no loader takes for a finished one."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sqpd.client.dataset_integrity import (
    ShardIntegrityError,
    read_verified_shard,
    shard_path,
    verify_dataset,
)
from sqpd.client.sim import dataset_format as fmt
from sqpd.service.cli import main

pytestmark = pytest.mark.timeout(300)


@pytest.fixture
def dataset(tiny_dataset: Path, tmp_path: Path) -> Path:
    """A copy of the tiny dataset this test may damage."""
    return Path(shutil.copytree(tiny_dataset, tmp_path / "data"))


def _first_shard(root: Path) -> dict[str, object]:
    entry: dict[str, object] = fmt.read_manifest(root)["splits"]["train"]["shards"][0]
    return entry


def test_an_altered_shard_is_refused_on_read_and_by_data_verify(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sqpd.models.data import load_split_arrays

    assert main(["data", "verify", str(dataset)]) == 0
    assert "verified" in capsys.readouterr().out
    entry = _first_shard(dataset)
    path = shard_path(dataset, entry)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: same size, other content
    path.write_bytes(bytes(data))
    os.utime(path, ns=(time.time_ns(), time.time_ns() + 1_000_000))
    with pytest.raises(ShardIntegrityError, match="sha256"):
        load_split_arrays(dataset, "train", ("sq_size",))
    assert main(["data", "verify", str(dataset)]) == 1
    out = capsys.readouterr().out
    assert str(path) in out
    assert "1 of" in out
    # The opt-out skips the hash (for speed), never the containment check.
    assert read_verified_shard(dataset, entry, verify=False)


def test_a_verified_shard_is_hashed_once_per_process(
    dataset: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    entry = _first_shard(dataset)
    calls: list[Path] = []
    original = fmt.file_sha256

    def counting(path: Path) -> str:  # the real hash, counted
        calls.append(path)
        return original(path)

    monkeypatch.setattr(fmt, "file_sha256", counting)
    for _ in range(3):
        read_verified_shard(dataset, entry)
    assert len(calls) == 1


@pytest.mark.parametrize("name", ["../outside.npz", "/etc/passwd", "train/../../x.npz", ""])
def test_manifest_entries_must_stay_inside_the_dataset(dataset: Path, name: str) -> None:
    manifest = json.loads((dataset / fmt.MANIFEST).read_text())
    manifest["splits"]["train"]["shards"][0]["file"] = name
    (dataset / fmt.MANIFEST).write_text(json.dumps(manifest))
    entry = manifest["splits"]["train"]["shards"][0]
    with pytest.raises(ShardIntegrityError, match=r"outside the dataset|no file name"):
        read_verified_shard(dataset, entry, verify=False)
    assert verify_dataset(dataset).problems


def test_a_symlink_leading_out_of_the_dataset_is_refused(dataset: Path, tmp_path: Path) -> None:
    entry = _first_shard(dataset)
    path = dataset / str(entry["file"])
    outside = tmp_path / "elsewhere.npz"
    shutil.move(path, outside)
    path.symlink_to(outside)
    with pytest.raises(ShardIntegrityError, match="outside the dataset"):
        read_verified_shard(dataset, entry)


def test_generate_killed_at_random_times_never_leaves_a_dataset_that_loads(
    tmp_path: Path,
) -> None:
    out = tmp_path / "killed"
    command = [
        sys.executable, "-m", "sqpd.service.cli", "data", "generate", str(out),
        "--train", "96", "--val", "4", "--test", "4", "--shard-size", "4",
        "--objects", "2,3", "--width", "160", "--height", "120", "--no-progress",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    rng = random.Random(15)
    interrupted = 0
    for _ in range(3):
        child = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.8, 2.0))
        child.send_signal(signal.SIGKILL)
        child.wait(30)
        if (out / fmt.MANIFEST).exists():  # it finished before the kill: whole
            assert verify_dataset(out).problems == []
            break
        interrupted += any(out.rglob("shard-*.npz"))
        with pytest.raises(FileNotFoundError, match="not a finished"):
            fmt.read_manifest(out)
    assert interrupted >= 1  # some kills landed while shards were being written
    finished = subprocess.run(command, env=env, stdout=subprocess.DEVNULL, timeout=240)
    assert finished.returncode == 0
    report = verify_dataset(out)
    assert report.problems == []
    assert report.shards == 26
