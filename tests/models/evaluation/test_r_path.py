"""The R-path evaluation by segmenter (evaluation.r_path) on the tiny simulated dataset and the
bundled checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest

from sqpd.models.checkpoints import load_dynamics, load_recognition, load_segmentation
from sqpd.models.evaluation.r_path import evaluate_r_path
from sqpd.models.pipeline import GTPipeline


def test_r_path_rows_per_segmenter(tiny_dataset: Path, bundled_weights: Path) -> None:
    result = evaluate_r_path(
        tiny_dataset,
        GTPipeline(load_dynamics(bundled_weights / "dynamics")),
        load_segmentation(bundled_weights / "segmentation"),
        load_recognition(bundled_weights / "recognition"),
        ("ground-truth", "learned", "refined", "euclidean"),
        chunk=3,
    )
    rows = {(r["objects"], r["method"]): r for r in result["json"]["rows"]}
    truth = rows[("Total", "ground-truth with repulsion")]
    assert truth["mean_iou"] == pytest.approx(1.0)
    assert truth["wrong_count"] == 0.0
    assert rows[("Total", "euclidean w/o repulsion")]["mean_iou"] > 0.8
    for name in ("learned", "refined", "euclidean"):
        without = rows[("Total", f"{name} w/o repulsion")]
        with_ = rows[("Total", f"{name} with repulsion")]
        assert without["mean_iou"] == with_["mean_iou"]  # same segmentation, two predictions
        assert 0.0 < without["flow_error"] < 10.0
    assert "| Total | ground-truth w/o repulsion |" in result["markdown"]
