"""The ``sqpd-push`` dataset as tensors: its identity (seed, content hash) and its splits.

World frame = robot base frame, metres; quaternions scalar-last (x, y, z, w). The on-disk format
itself is :mod:`sqpd.client.sim.dataset_format` (no torch).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sqpd.client.dataset_integrity import read_verified_shard
from sqpd.client.sim import dataset_format as fmt
from sqpd.models.scene import SceneBatch


def dataset_hash(root: str | Path) -> str:
    """sha256 of the dataset's manifest, which lists every shard's sha256: one content hash."""
    return hashlib.sha256((Path(root) / fmt.MANIFEST).read_bytes()).hexdigest()


def dataset_seed(root: str | Path) -> int:
    """The seed the dataset was generated with."""
    return int(fmt.read_manifest(Path(root))["seed"])


def load_split_arrays(
    root: str | Path, split: str, fields: tuple[str, ...], clean_only: bool = True
) -> dict[str, Tensor]:
    """All clean (status ok) records of a split, or all of them, stacked per field, as tensors.

    Reads the shards directly (they are memory-mapped), each checked first: inside the
    dataset folder, and (once per process, unless ``SQPD_VERIFY_SHARDS=0``) of the sha256 the
    manifest lists (:func:`sqpd.client.dataset_integrity.read_verified_shard`).
    """
    manifest = fmt.read_manifest(Path(root))
    if split not in manifest["splits"]:
        raise ValueError(f"split {split!r} not in {root} (has {sorted(manifest['splits'])})")
    chunks: dict[str, list[np.ndarray[Any, Any]]] = {f: [] for f in (*fields, "n_objects")}
    for shard in manifest["splits"][split]["shards"]:
        arrays = read_verified_shard(Path(root), shard)
        ok = np.asarray(arrays["status"]) == 0 if clean_only else slice(None)
        for name in chunks:
            chunks[name].append(np.asarray(arrays[name])[ok])
    return {name: torch.from_numpy(np.concatenate(parts)) for name, parts in chunks.items()}


def scenes_from_arrays(arrays: Mapping[str, Tensor], when: str = "before") -> SceneBatch:
    """A float64 :class:`SceneBatch` of the ground-truth objects ``before`` or ``after`` the push
    (slots beyond ``n_objects`` become padding)."""
    slots = arrays["sq_size"].shape[1]
    mask = torch.arange(slots) < arrays["n_objects"].long()[:, None]
    return SceneBatch.from_padded(
        arrays["sq_size"].double(),
        arrays["sq_exponents"].double(),
        arrays[f"positions_{when}"].double(),
        arrays[f"quaternions_{when}"].double(),
        mask,
    )


SCENE_FIELDS = (
    "sq_size",
    "sq_exponents",
    "positions_before",
    "quaternions_before",
    "positions_after",
    "quaternions_after",
    "push_start",
    "push_direction",
)
