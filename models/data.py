"""A lazily reading PyTorch ``Dataset`` over the ``sqpd-push`` on-disk format.

Shards are opened (memory-mapped) on first use and only the rows asked for are read, so a
``DataLoader`` with worker processes touches each shard page as it needs it. One item is one push
record: a dict of tensors with the shapes of ``sqpd.client.sim.dataset_format.RECORD_FIELDS``
(objects padded to 4 slots; ``object_mask`` (4,) marks the real ones). World frame = robot base
frame, metres; quaternions scalar-last (x, y, z, w).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch.utils.data import Dataset

from sqpd.client.sim import dataset_format as fmt


class PushDataset(Dataset[dict[str, torch.Tensor]]):
    """Push records of one split.

    Args:
        root: dataset folder (with ``manifest.json``).
        split: "train", "val", "test" or "sequences".
        statuses: keep only records with these status names (default: clean pushes only).
        fields: keys to return (default: all of ``RECORD_FIELDS``).
        verify: check every shard's sha256 against the manifest on construction.
        cache_shards: how many opened shards to keep per process.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        statuses: Iterable[str] = ("ok",),
        fields: Iterable[str] | None = None,
        verify: bool = False,
        cache_shards: int = 4,
    ) -> None:
        self.root = Path(root)
        manifest = fmt.read_manifest(self.root)
        if split not in manifest["splits"]:
            raise ValueError(
                f"split {split!r} not in {self.root} (has {sorted(manifest['splits'])})"
            )
        codes = {v: k for k, v in fmt.STATUS_NAMES.items()}
        unknown = set(statuses) - set(codes)
        if unknown:
            raise ValueError(f"unknown statuses {sorted(unknown)}; known: {sorted(codes)}")
        keep = np.array(sorted(codes[s] for s in statuses), dtype=np.int8)
        self.fields = tuple(fields) if fields is not None else tuple(fmt.RECORD_FIELDS)
        bad = set(self.fields) - set(fmt.RECORD_FIELDS)
        if bad:
            raise ValueError(f"unknown fields {sorted(bad)}")
        self.split_info: dict[str, Any] = manifest["splits"][split]
        self._paths: list[Path] = []
        index: list[tuple[int, int]] = []
        for k, shard in enumerate(self.split_info["shards"]):
            path = self.root / shard["file"]
            if verify and fmt.file_sha256(path) != shard["sha256"]:
                raise ValueError(f"{path}: sha256 differs from the manifest")
            self._paths.append(path)
            status = np.asarray(fmt.read_shard(path)["status"])
            index.extend((k, int(r)) for r in np.flatnonzero(np.isin(status, keep)))
        self._index = index
        self._cache: OrderedDict[int, dict[str, NDArray[Any]]] = OrderedDict()
        self._cache_size = max(1, cache_shards)

    def __len__(self) -> int:
        return len(self._index)

    def _shard(self, k: int) -> dict[str, NDArray[Any]]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        arrays = fmt.read_shard(self._paths[k])
        self._cache[k] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} records")
        k, row = self._index[i]
        arrays = self._shard(k)
        item = {name: torch.from_numpy(np.array(arrays[name][row])) for name in self.fields}
        n = int(arrays["n_objects"][row])
        item["object_mask"] = torch.arange(fmt_max_objects(arrays)) < n
        return item

    def __getstate__(self) -> dict[str, Any]:
        # Memory maps are not sent to DataLoader workers; each reopens what it reads.
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()
        return state


def fmt_max_objects(arrays: dict[str, NDArray[Any]]) -> int:
    """Number of object slots in a shard (4 in format version 1)."""
    return int(arrays["object_kind"].shape[1])
