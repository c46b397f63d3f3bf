"""Segmentation training (small preset, 256 points) on the tiny simulated dataset: two epochs in
two invocations (resume), the best checkpoint and its sidecar, the CLI, bad settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sqpd.models.checkpoints import load_segmentation, read_sidecar
from sqpd.models.nets.segmentation import SegmentationConfig
from sqpd.models.training.segmentation import SegmentationTrainConfig, train_segmentation
from sqpd.service.cli import main


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def test_segmentation_trains_resumes_and_keeps_the_best(tiny_dataset: Path, tmp_path: Path) -> None:
    def config(stop_after: int | None) -> SegmentationTrainConfig:
        return SegmentationTrainConfig(
            data=str(tiny_dataset),
            out=str(tmp_path),
            epochs=2,
            batch_size=4,
            points=256,
            stop_after=stop_after,
        )

    train_segmentation(config(stop_after=1))
    assert [c["epoch"] for c in _curves(tmp_path)] == [1]
    best = train_segmentation(config(stop_after=None))
    curves = _curves(tmp_path)
    assert [c["epoch"] for c in curves] == [1, 2]
    assert all(0.0 <= c["val_mean_iou"] <= 1.0 for c in curves)
    sidecar = read_sidecar(best)
    top = max(curves, key=lambda c: c["val_mean_iou"])
    assert sidecar["kind"] == "segmentation"
    assert sidecar["metrics"]["val"]["mean_iou"] == pytest.approx(top["val_mean_iou"])
    assert sidecar["data"]["hash"] is not None
    network = load_segmentation(best)
    assert network.config == SegmentationConfig.small()


def test_cli_trains_a_segmentation_network(tiny_dataset: Path, tmp_path: Path) -> None:
    code = main(["train", "segmentation", "--data", str(tiny_dataset), "--out", str(tmp_path),
                 "--epochs", "1", "--batch-size", "4", "--points", "128", "--max-train", "4",
                 "--max-val", "2"])  # fmt: skip
    assert code == 0
    assert (tmp_path / "best.safetensors").exists()
    assert "train segmentation" in read_sidecar(tmp_path / "best")["training"]["command"]


def test_bad_segmentation_training_settings_fail_clearly(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="preset"):
        SegmentationTrainConfig(data=str(tiny_dataset), out=str(tmp_path), preset="huge")
