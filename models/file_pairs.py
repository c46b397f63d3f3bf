"""Pairs of files that must change together: a ``.safetensors`` file and its JSON sidecar (the
checkpoints' ``NAME.*``, the trainers' resumable ``last.*``).

Writing (:func:`write_pair`): both files go to a fresh folder ``.NAME.<random>.pending`` next to
their final place, are fsynced, the folder is fsynced, then the tensors file and the sidecar are
renamed into place one after the other and the parent folder is fsynced. Every pair carries a
random ``pair_id``, in the tensors file's header metadata and in the sidecar.

A crash can leave three states: before the first rename (the previous pair, whole, and a
pending folder: :func:`read_pair_sidecar` answers the previous version); between the renames
(new tensors, old sidecar: the pair ids differ, and the pending folder holds the new sidecar,
which :func:`read_pair_sidecar` answers: the new version, whole; without it, a clear
:class:`MixedPairError`); after both (the new pair). Loading therefore never sees a mixed pair.
A later :func:`write_pair` of the same name removes leftover pending folders.

Crash injection for tests: with ``SQPD_CRASH_AT=between-renames`` in the environment the
writing process kills itself (SIGKILL) between the two renames.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from safetensors import safe_open

#: The sidecar key and the safetensors metadata key holding a pair's id.
PAIR_ID = "pair_id"
PENDING_SUFFIX = ".pending"
#: Environment variable naming a crash point of :func:`write_pair` (tests only).
CRASH_ENV = "SQPD_CRASH_AT"


class MixedPairError(ValueError):
    """The tensors file and the sidecar belong to different saves (an interrupted save)."""


def new_pair_id() -> str:
    """A fresh random pair id (hex)."""
    return uuid.uuid4().hex


def _fsync(path: Path) -> None:
    """fsync a file or a folder (folders: where the platform allows opening them)."""
    flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() and hasattr(os, "O_DIRECTORY") else 0)
    try:
        fd = os.open(path, flags)
    except OSError:  # pragma: no cover - folders cannot be opened on some platforms
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _crash_point(name: str) -> None:
    if os.environ.get(CRASH_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)


def pending_folders(tensor_path: Path) -> list[Path]:
    """Leftover pending folders of the pair whose tensors file is ``tensor_path``."""
    stem = tensor_path.name.removesuffix(".safetensors")
    parent = tensor_path.parent
    if not parent.is_dir():
        return []
    return sorted(p for p in parent.glob(f".{stem}.*{PENDING_SUFFIX}") if p.is_dir())


def write_pair(
    tensor_path: Path,
    sidecar_path: Path,
    write_tensors: Callable[[Path, str], None],
    sidecar: Callable[[Path, str], dict[str, Any]],
) -> None:
    """Write a tensors file and its sidecar so that a reader sees the old pair or the new one.

    Args:
        tensor_path, sidecar_path: the final paths (same folder).
        write_tensors: ``write_tensors(path, pair_id)`` writes the tensors file at ``path`` with
            ``pair_id`` under :data:`PAIR_ID` in its metadata.
        sidecar: ``sidecar(tensors_written, pair_id)`` returns the sidecar's content (it may
            hash the written tensors file); :data:`PAIR_ID` is set in it.
    """
    parent = tensor_path.parent
    parent.mkdir(parents=True, exist_ok=True)
    stale = pending_folders(tensor_path)
    stem = tensor_path.name.removesuffix(".safetensors")
    pending = Path(tempfile.mkdtemp(prefix=f".{stem}.", suffix=PENDING_SUFFIX, dir=parent))
    pair_id = new_pair_id()
    tensors_tmp, sidecar_tmp = pending / tensor_path.name, pending / sidecar_path.name
    write_tensors(tensors_tmp, pair_id)
    os.chmod(tensors_tmp, 0o644)  # safetensors creates 0600 files
    _fsync(tensors_tmp)
    content = {**sidecar(tensors_tmp, pair_id), PAIR_ID: pair_id}
    sidecar_tmp.write_text(json.dumps(content, indent=2) + "\n")
    _fsync(sidecar_tmp)
    _fsync(pending)
    os.replace(tensors_tmp, tensor_path)
    _crash_point("between-renames")
    os.replace(sidecar_tmp, sidecar_path)
    _fsync(parent)
    for folder in (pending, *stale):
        shutil.rmtree(folder, ignore_errors=True)
    _fsync(parent)


def tensors_pair_id(tensor_path: Path) -> str | None:
    """The pair id in a tensors file's header (None when it has none: an older file)."""
    try:
        with safe_open(str(tensor_path), framework="pt") as f:
            metadata = f.metadata() or {}
    except Exception as exc:
        raise ValueError(
            f"{tensor_path}: corrupted tensors file, unreadable header: {exc}"
        ) from exc
    value = metadata.get(PAIR_ID)
    return value if isinstance(value, str) else None


def read_pair_sidecar(
    tensor_path: Path, sidecar_path: Path, parse: Callable[[Path], dict[str, Any]]
) -> dict[str, Any]:
    """The sidecar that belongs to the tensors file at ``tensor_path``.

    ``parse(path)`` reads and checks one sidecar file. Pairs written before pair ids existed
    (no id on either side) are returned as they are (their sha256 still guards them).

    Raises:
        MixedPairError: the files are of different saves and no pending folder holds the
            sidecar of these tensors.
    """
    sidecar = parse(sidecar_path)
    if not tensor_path.is_file():
        return sidecar
    ours = tensors_pair_id(tensor_path)
    theirs = sidecar.get(PAIR_ID)
    if ours == theirs or (ours is None and theirs is None):
        return sidecar
    for folder in reversed(pending_folders(tensor_path)):
        candidate = folder / sidecar_path.name
        if candidate.is_file():
            try:
                pending = parse(candidate)
            except ValueError:
                continue
            if pending.get(PAIR_ID) == ours:
                return pending  # the save was cut between its renames: the new pair, whole
    raise MixedPairError(
        f"{tensor_path} (pair {ours}) and {sidecar_path} (pair {theirs}) are of different "
        "saves (an interrupted save): save the checkpoint again or restore both files"
    )


__all__ = [
    "CRASH_ENV",
    "PAIR_ID",
    "MixedPairError",
    "pending_folders",
    "read_pair_sidecar",
    "tensors_pair_id",
    "write_pair",
]
