"""``sqpd eval --sections segmentation`` on the tiny simulated dataset and a small packed one,
with the bundled recognition network."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.client.sim.episode import SceneConfig
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.client.sim.task import PlacementConfig
from sqpd.models.evaluation.segmentation import load_segmentation_clouds
from sqpd.service.cli import main


@pytest.fixture(scope="module")
def packed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 packed scenes of 2-4 objects (about 1 s)."""
    out = tmp_path_factory.mktemp("packed")
    scene = SceneConfig(n_objects=1, placement=PlacementConfig(contact_gap=(0.0, 0.002)))
    generate(GenerateConfig(out=out, seed=2, train=0, val=0, test=6, object_counts=(2, 3, 4),
                            sizes="fresh", scene=scene, progress=False))  # fmt: skip
    return out


def test_segmentation_section_scores_each_segmenter_on_each_dataset(
    tiny_dataset: Path, packed: Path, tmp_path: Path
) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "EVALUATION.md"
    assert main(["eval", "--fresh-data", str(tiny_dataset), "--packed-data", str(packed),
                 "--sections", "segmentation", "--segmentation-segmenters",
                 "ground-truth,euclidean,contact", "--r-limit", "6", "--out", str(out),
                 "--threads", "1"]) == 0  # fmt: skip
    text = out.read_text()
    assert "## Segmentation of touching objects" in text
    tables = json.loads(out.with_suffix(".json").read_text())["sections"]["segmentation"]["json"]
    assert len(tables) == 3
    packed_rows = {r["method"]: r for t, rows in tables.items() if "Packed" in t for r in rows
                   if r["objects"] == "Total"}  # fmt: skip
    truth = packed_rows["ground-truth"]
    assert truth["mean_iou"] == pytest.approx(1.0)
    assert truth["wrong_count"] == 0.0
    assert 0.0 < truth["centre_p50"] < 1.0  # cm: the recognised centres of the true segments
    assert packed_rows["euclidean"]["merged"] > packed_rows["contact"]["merged"]
    assert packed_rows["contact"]["mean_iou"] > packed_rows["euclidean"]["mean_iou"]


def test_clouds_keep_only_objects_seen_with_enough_points(tiny_dataset: Path) -> None:
    data = load_segmentation_clouds(tiny_dataset, "test", "after", min_points=50)
    for b in range(len(data.counts)):
        labels = data.labels[b]
        counts = torch.bincount(labels[labels >= 0], minlength=int(data.counts[b]))
        assert len(counts) == int(data.counts[b])
        assert bool((counts >= 50).all())
    with pytest.raises(ValueError, match="when must be"):
        load_segmentation_clouds(tiny_dataset, "test", "during")
