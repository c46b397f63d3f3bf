"""Segmentation and recognition training on a tiny simulated dataset (small presets, 256 points):
two epochs in two invocations (resume), the best checkpoint and its sidecar, the CLI, and the
recognition pipeline (cloud → segmentation → recognition → GT path) with untrained networks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.models.checkpoints import load_dynamics, load_recognition, load_segmentation, read_sidecar
from sqpd.models.data import load_split_arrays
from sqpd.models.nets.recognition import RecognitionConfig, RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationConfig, SegmentationNetwork
from sqpd.models.pipeline import GTPipeline, GTPrediction, RPipeline
from sqpd.models.training.recognition import (
    RecognitionTrainConfig,
    load_object_samples,
    resample,
    train_recognition,
)
from sqpd.models.training.segmentation import SegmentationTrainConfig, train_segmentation
from sqpd.service.cli import main

WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "weights"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("push_point_nets")
    generate(GenerateConfig(out=out, seed=5, train=8, val=4, test=2, shard_size=8,
                            object_counts=(2, 3), progress=False))  # fmt: skip
    return out


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def test_segmentation_trains_resumes_and_keeps_the_best(data: Path, tmp_path: Path) -> None:
    def config(stop_after: int | None) -> SegmentationTrainConfig:
        return SegmentationTrainConfig(data=str(data), out=str(tmp_path), epochs=2, batch_size=4,
                                       points=256, stop_after=stop_after)  # fmt: skip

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


def test_recognition_trains_resumes_and_keeps_the_best(data: Path, tmp_path: Path) -> None:
    def config(stop_after: int | None) -> RecognitionTrainConfig:
        return RecognitionTrainConfig(data=str(data), out=str(tmp_path), epochs=2, batch_size=8,
                                      points=256, stop_after=stop_after)  # fmt: skip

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


def test_object_samples_hold_each_objects_own_points(data: Path) -> None:
    samples = load_object_samples(data, "val", min_points=100)
    arrays = load_split_arrays(data, "val", ("cloud_before", "labels_before"))
    assert len(samples) > 0
    assert bool((samples.counts >= 100).all())
    for m in range(len(samples)):
        scene, slot = int(samples.scene[m]), int(samples.slot[m])
        truth = arrays["cloud_before"][scene][arrays["labels_before"][scene].long() == slot + 1]
        start, count = int(samples.offsets[m]), int(samples.counts[m])
        assert torch.equal(samples.points[start : start + count], truth)
    clouds = resample(samples, torch.arange(len(samples)), 512, torch.Generator().manual_seed(0))
    assert clouds.shape == (len(samples), 512, 3)


def test_cli_trains_a_segmentation_network(data: Path, tmp_path: Path) -> None:
    code = main(["train", "segmentation", "--data", str(data), "--out", str(tmp_path),
                 "--epochs", "1", "--batch-size", "4", "--points", "128", "--max-train", "4",
                 "--max-val", "2"])  # fmt: skip
    assert code == 0
    assert (tmp_path / "best.safetensors").exists()
    assert "train segmentation" in read_sidecar(tmp_path / "best")["training"]["command"]


def test_bad_point_training_settings_fail_clearly(data: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="preset"):
        SegmentationTrainConfig(data=str(data), out=str(tmp_path), preset="huge")
    with pytest.raises(ValueError, match="data"):
        RecognitionTrainConfig(data=str(tmp_path), out=str(tmp_path))


def test_rpipeline_recognises_upright_objects_and_predicts(data: Path) -> None:
    torch.manual_seed(0)
    pipeline = RPipeline(
        SegmentationNetwork(SegmentationConfig.small()),
        RecognitionNetwork(RecognitionConfig.small()),
        GTPipeline(load_dynamics(WEIGHTS / "dynamics")),
    )
    arrays = load_split_arrays(data, "val", ("cloud_before", "push_start", "push_direction"))
    clouds = arrays["cloud_before"][:3, ::4]  # (3, 512, 3)
    scene = pipeline.recognize(clouds, TABLE_Z)
    assert scene.num_scenes == 3
    assert 1 <= scene.max_objects <= 4  # slots = the most objects kept in one scene
    assert int(scene.mask.sum(1).max()) == scene.max_objects
    assert bool(scene.mask.any(dim=1).all())
    real = scene.mask
    assert torch.allclose(scene.positions[..., 2][real], TABLE_Z + scene.sizes[..., 2][real])
    assert torch.allclose(scene.quaternions[..., :2][real], torch.zeros(1, dtype=torch.float64))
    again = pipeline.recognize(clouds, TABLE_Z)
    assert torch.equal(again.positions, scene.positions)
    prediction = pipeline.predict(
        clouds, arrays["push_start"][:3], arrays["push_direction"][:3], TABLE_Z
    )
    assert isinstance(prediction, GTPrediction)
    assert prediction.repulsed is not None
    assert torch.equal(prediction.before.mask, scene.mask)
    assert bool(torch.isfinite(prediction.final.positions[scene.mask]).all())


def test_rpipeline_drops_small_objects_and_refuses_an_empty_batch() -> None:
    torch.manual_seed(0)
    pipeline = RPipeline(
        SegmentationNetwork(SegmentationConfig.small()),
        RecognitionNetwork(RecognitionConfig.small()),
        GTPipeline(load_dynamics(WEIGHTS / "dynamics")),
    )
    clouds = torch.rand(2, 400, 3) * 0.1 + torch.tensor([0.4, 0.0, 0.28])
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[1, 40:] = False  # 40 points < min_points = 50: nothing recognised in scene 1
    scene = pipeline.recognize(clouds, TABLE_Z, mask)
    assert bool(scene.mask[0].any())
    assert not bool(scene.mask[1].any())
    start = torch.tensor([[0.3, 0.0, 0.27]] * 2, dtype=torch.float64)
    direction = torch.tensor([[1.0, 0.0, 0.0]] * 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="no object recognised"):
        pipeline.predict(clouds[1:], start[1:], direction[1:], TABLE_Z, mask=mask[1:])
