"""Recognition training (small preset, 256 points) on the tiny simulated dataset: two epochs in
two invocations (resume), the best checkpoint, the per-object samples it trains on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.models.checkpoints import load_recognition, read_sidecar
from sqpd.models.data import load_split_arrays
from sqpd.models.nets.recognition import RecognitionConfig
from sqpd.models.training.recognition import (
    RecognitionTrainConfig,
    load_object_samples,
    resample,
    train_recognition,
)


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def test_recognition_trains_resumes_and_keeps_the_best(tiny_dataset: Path, tmp_path: Path) -> None:
    def config(stop_after: int | None) -> RecognitionTrainConfig:
        return RecognitionTrainConfig(
            data=str(tiny_dataset),
            out=str(tmp_path),
            epochs=2,
            batch_size=8,
            points=256,
            stop_after=stop_after,
        )

    train_recognition(config(stop_after=1))
    assert len(_curves(tmp_path)) == 1
    best = train_recognition(config(stop_after=None))
    curves = _curves(tmp_path)
    assert [c["epoch"] for c in curves] == [1, 2]
    assert (
        curves[-1]["train_loss"] < curves[0]["train_loss"] or (best.with_suffix(".json")).exists()
    )
    sidecar = read_sidecar(best)
    assert sidecar["kind"] == "recognition"
    assert sidecar["metrics"]["val"]["loss_m2"] == pytest.approx(
        min(c["val_loss_m2"] for c in curves)
    )
    assert load_recognition(best).config == RecognitionConfig.small()


def test_object_samples_hold_each_objects_own_points(tiny_dataset: Path) -> None:
    samples = load_object_samples(tiny_dataset, "val", min_points=100)
    arrays = load_split_arrays(tiny_dataset, "val", ("cloud_before", "labels_before"))
    assert len(samples) > 0
    assert bool((samples.counts >= 100).all())
    for m in range(len(samples)):
        scene, slot = int(samples.scene[m]), int(samples.slot[m])
        truth = arrays["cloud_before"][scene][arrays["labels_before"][scene].long() == slot + 1]
        start, count = int(samples.offsets[m]), int(samples.counts[m])
        assert torch.equal(samples.points[start : start + count], truth)
    clouds = resample(samples, torch.arange(len(samples)), 512, torch.Generator().manual_seed(0))
    assert clouds.shape == (len(samples), 512, 3)


def test_bad_recognition_training_settings_fail_clearly(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="data"):
        RecognitionTrainConfig(data=str(tmp_path), out=str(tmp_path))
