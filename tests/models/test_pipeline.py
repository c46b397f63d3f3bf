"""The recognition pipeline (cloud → segmentation → recognition → GT path) with untrained
segmentation and recognition networks (small presets) and the bundled dynamics checkpoint."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.data import load_split_arrays
from sqpd.models.nets.recognition import RecognitionConfig, RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationConfig, SegmentationNetwork
from sqpd.models.pipeline import GTPipeline, GTPrediction, RPipeline


def test_rpipeline_recognises_upright_objects_and_predicts(
    tiny_dataset: Path, bundled_weights: Path
) -> None:
    torch.manual_seed(0)
    pipeline = RPipeline(
        SegmentationNetwork(SegmentationConfig.small()),
        RecognitionNetwork(RecognitionConfig.small()),
        GTPipeline(load_dynamics(bundled_weights / "dynamics")),
    )
    arrays = load_split_arrays(
        tiny_dataset, "val", ("cloud_before", "push_start", "push_direction")
    )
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


def test_rpipeline_drops_small_objects_and_refuses_an_empty_batch(bundled_weights: Path) -> None:
    torch.manual_seed(0)
    pipeline = RPipeline(
        SegmentationNetwork(SegmentationConfig.small()),
        RecognitionNetwork(RecognitionConfig.small()),
        GTPipeline(load_dynamics(bundled_weights / "dynamics")),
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
