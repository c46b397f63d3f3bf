"""The lazily reading PushDataset over the sqpd-push format."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.models.data import PushDataset


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("push_small")
    generate(
        GenerateConfig(
            out=out,
            seed=4,
            train=6,
            val=2,
            test=0,
            sequences=1,
            sequence_length=3,
            shard_size=4,
            progress=False,
        )
    )
    return out


def test_items_are_tensors_with_the_documented_shapes(root: Path) -> None:
    ds = PushDataset(root, "train", statuses=fmt.STATUS_NAMES.values())
    assert len(ds) == 6
    item = ds[0]
    assert item["cloud_before"].shape == (2048, 3)
    assert item["cloud_before"].dtype == torch.float32
    assert item["labels_after"].shape == (2048,)
    assert item["positions_before"].shape == (4, 3)
    assert item["quaternions_after"].shape == (4, 4)
    assert item["surface_points"].shape == (4, 512, 3)
    assert item["object_mask"].sum() == item["n_objects"]
    assert set(fmt.RECORD_FIELDS) <= set(item)


def test_items_match_the_shards(root: Path) -> None:
    ds = PushDataset(root, "train", statuses=fmt.STATUS_NAMES.values())
    manifest = fmt.read_manifest(root)
    first = fmt.read_shard(root / manifest["splits"]["train"]["shards"][1]["file"])
    np.testing.assert_array_equal(ds[4]["cloud_after"].numpy(), first["cloud_after"][0])
    np.testing.assert_array_equal(ds[-1]["positions_after"].numpy(), first["positions_after"][1])


def test_status_filter_and_field_selection(root: Path) -> None:
    every = PushDataset(root, "sequences", statuses=fmt.STATUS_NAMES.values())
    assert len(every) == 3
    ok = PushDataset(root, "sequences", fields=["cloud_before", "status"])
    assert len(ok) <= 3
    assert all(int(ok[i]["status"]) == 0 for i in range(len(ok)))
    assert set(ok[0]) == {"cloud_before", "status", "object_mask"}


def test_bad_arguments(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="split 'nope'"):
        PushDataset(root, "nope")
    with pytest.raises(ValueError, match="unknown statuses"):
        PushDataset(root, "train", statuses=["fine"])
    with pytest.raises(ValueError, match="unknown fields"):
        PushDataset(root, "train", fields=["colour"])
    with pytest.raises(FileNotFoundError):
        PushDataset(tmp_path, "train")
    with pytest.raises(IndexError):
        PushDataset(root, "val", statuses=fmt.STATUS_NAMES.values())[2]


def test_verify_detects_a_changed_shard(root: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    assert len(PushDataset(copy, "val", verify=True, statuses=fmt.STATUS_NAMES.values())) == 2
    shard = copy / fmt.read_manifest(copy)["splits"]["val"]["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[-200] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        PushDataset(copy, "val", verify=True)


def test_pickles_without_open_shards_and_batches(root: Path) -> None:
    ds = PushDataset(
        root, "train", statuses=fmt.STATUS_NAMES.values(), fields=["cloud_before", "sq_size"]
    )
    _ = ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[0]["cloud_before"], ds[0]["cloud_before"])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["cloud_before"].shape == (3, 2048, 3)
