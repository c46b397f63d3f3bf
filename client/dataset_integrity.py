"""Integrity of an ``sqpd-push`` dataset on read (no torch): every shard a manifest names must lie
inside the dataset folder and hash to the sha256 the manifest lists.

:func:`read_verified_shard` is how loaders read a shard: the path is checked for containment,
and the file's sha256 is compared with the manifest's the first time this process reads it
(remembered by path, size and modification time, so later reads cost nothing). Setting
``SQPD_VERIFY_SHARDS=0`` skips the hash (containment is always checked). :func:`verify_dataset`
checks every shard at once (``sqpd data verify FOLDER``).
"""

from __future__ import annotations

import argparse
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt

#: Environment switch: ``0`` skips the shards' hash check on read (containment still holds).
VERIFY_ENV = "SQPD_VERIFY_SHARDS"

_verified: set[tuple[str, int, int, str]] = set()
_lock = threading.Lock()


class ShardIntegrityError(ValueError):
    """A manifest's shard entry points outside the dataset, or the shard is missing or altered."""


def shard_path(root: Path, entry: Mapping[str, Any]) -> Path:
    """The path of a manifest shard entry's file, inside ``root``.

    Raises:
        ShardIntegrityError: the entry's ``file`` is not a relative path that stays inside
            ``root`` (absolute, ``..``, a symbolic link leading out).
    """
    name = entry.get("file")
    if not isinstance(name, str) or not name:
        raise ShardIntegrityError(f"{root}: a shard entry has no file name: {dict(entry)!r:.200}")
    relative = PurePosixPath(name)
    base = Path(root).resolve()
    target = (base / relative).resolve()
    if relative.is_absolute() or ".." in relative.parts or not target.is_relative_to(base):
        raise ShardIntegrityError(
            f"{root}: shard entry {name!r} points outside the dataset folder (refused)"
        )
    return target


def _key(path: Path, sha: str) -> tuple[str, int, int, str]:
    stat = path.stat()
    return str(path), stat.st_size, stat.st_mtime_ns, sha


def verify_shard(root: Path, entry: Mapping[str, Any], *, remember: bool = True) -> Path:
    """Check one shard entry (containment, presence, sha256); return the shard's path.

    With ``remember``, a shard verified before in this process (same path, size and
    modification time) is not hashed again.

    Raises:
        ShardIntegrityError: outside the folder, missing, no sha256 listed, or altered.
    """
    path = shard_path(root, entry)
    if not path.is_file():
        raise ShardIntegrityError(f"{path}: shard listed in the manifest is missing")
    expected = entry.get("sha256")
    if not isinstance(expected, str):
        raise ShardIntegrityError(f"{path}: the manifest lists no sha256 for this shard")
    key = _key(path, expected)
    with _lock:
        if remember and key in _verified:
            return path
    actual = fmt.file_sha256(path)
    if actual != expected:
        raise ShardIntegrityError(
            f"{path}: shard altered or truncated: sha256 {actual[:16]}… differs from the "
            f"manifest's {expected[:16]}…"
        )
    if remember:
        with _lock:
            _verified.add(key)
    return path


def read_verified_shard(
    root: Path, entry: Mapping[str, Any], verify: bool | None = None
) -> dict[str, NDArray[Any]]:
    """The arrays of a manifest's shard entry (:func:`fmt.read_shard`), checked first.

    Args:
        root: the dataset folder.
        entry: the shard's manifest entry (``file``, ``sha256``, ...).
        verify: hash the shard (once per process); None: unless ``SQPD_VERIFY_SHARDS=0``.
    """
    check = os.environ.get(VERIFY_ENV, "1") != "0" if verify is None else verify
    path = verify_shard(root, entry) if check else shard_path(root, entry)
    return fmt.read_shard(path)


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify_dataset` found: shards checked, their bytes, and each problem."""

    shards: int
    bytes: int
    problems: list[str]


def verify_dataset(root: Path) -> VerifyReport:
    """Check every shard the manifest of ``root`` lists (hashing each one now)."""
    manifest = fmt.read_manifest(Path(root))
    shards, size, problems = 0, 0, []
    for split in manifest.get("splits", {}).values():
        for entry in split.get("shards", []):
            shards += 1
            try:
                path = verify_shard(Path(root), entry, remember=False)
            except ShardIntegrityError as exc:
                problems.append(str(exc))
                continue
            size += path.stat().st_size
    return VerifyReport(shards, size, problems)


def _run_verify(args: argparse.Namespace) -> int:
    report = verify_dataset(Path(args.root))
    for problem in report.problems:
        print(f"sqpd data verify: {problem}")
    if report.problems:
        print(f"{args.root}: {len(report.problems)} of {report.shards} shards failed")
        return 1
    print(f"{args.root}: {report.shards} shards ({report.bytes / 1e6:.1f} MB) verified")
    return 0


def add_verify_command(cmds: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``data verify`` to the ``sqpd data`` parser."""
    verify = cmds.add_parser(
        "verify", help="check every shard's sha256 against the manifest (exit 1 on a mismatch)"
    )
    verify.add_argument("root", help="dataset folder")
    verify.set_defaults(handler=_run_verify)


__all__ = [
    "ShardIntegrityError",
    "VerifyReport",
    "add_verify_command",
    "read_verified_shard",
    "shard_path",
    "verify_dataset",
    "verify_shard",
]
