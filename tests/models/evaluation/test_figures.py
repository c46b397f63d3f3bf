"""Figures 4.6 and 4.7 of ``sqpd eval`` on a tiny simulated dataset and the bundled checkpoints:
the PNGs, the report's figures section and the choice of scenes."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from matplotlib import image

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.models import metrics
from sqpd.models.checkpoints import load_dynamics, load_repulsion_config
from sqpd.models.evaluation.figures import (
    DPI,
    FIGURE_4_6_TITLES,
    FIGURE_4_7_TITLES,
    SUCCESS_IOU,
    choose_segmentation_scenes,
    figure_4_6,
    figure_inches,
    max_penetration_scenes,
)
from sqpd.models.evaluation.gt_path import load_test_scenes
from sqpd.models.pipeline import GTPipeline
from sqpd.service.cli import main

WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "weights"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("push_figures")
    # Seed 0: two of the four 3-object predictions penetrate (3.8 % and 2.8 %).
    generate(GenerateConfig(out=out, seed=0, train=0, val=0, test=12, shard_size=12,
                            object_counts=(2, 3, 4), progress=False))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def gt() -> GTPipeline:
    repulsion = load_repulsion_config(WEIGHTS / "repulsion")
    return GTPipeline(load_dynamics(WEIGHTS / "dynamics"), repulsion)


@pytest.fixture(scope="module")
def report(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``sqpd eval --sections figures`` into a fresh folder; the report's path."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("report") / "EVALUATION.md"
    assert main(["eval", "--data", str(data), "--out", str(out), "--sections", "figures"]) == 0
    return out


def expected_pixels(rows: int, columns: int) -> tuple[int, int]:
    width, height = figure_inches(rows, columns)
    return round(width * DPI), round(height * DPI)


def check_png(path: Path, pixels: tuple[int, int]) -> None:
    """A PNG of ``pixels`` (width, height) that shows something."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    assert struct.unpack(">II", data[16:24]) == pixels
    rgb = np.asarray(image.imread(path))[..., :3]
    assert rgb.shape[:2] == (pixels[1], pixels[0])
    assert float(rgb.var()) > 1e-3, "the picture is (almost) uniform"
    assert (rgb.min(axis=-1) < 0.9).mean() > 0.02, "the picture is (almost) blank"
    saturated = rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3
    assert saturated.sum() > 1000, "no coloured objects"


def section(report: Path) -> dict[str, Any]:
    stored: dict[str, Any] = json.loads(report.with_suffix(".json").read_text())
    figures: dict[str, Any] = stored["sections"]["figures"]
    return figures


def test_eval_writes_both_figures_beside_the_report(report: Path, data: Path) -> None:
    folder = report.parent / "evaluation_figures"
    entries = section(report)["json"]["figures"]
    assert [e["path"] for e in entries] == [
        "evaluation_figures/figure_4_6.png",
        "evaluation_figures/figure_4_7.png",
    ]
    counts = load_test_scenes(data).object_counts
    rows_4_6 = len(set(counts.tolist()) & {2, 3, 4})
    check_png(folder / "figure_4_6.png", expected_pixels(rows_4_6, len(FIGURE_4_6_TITLES)))
    check_png(folder / "figure_4_7.png", expected_pixels(5, len(FIGURE_4_7_TITLES)))
    assert [tuple(e["pixels"]) for e in entries] == [
        expected_pixels(rows_4_6, len(FIGURE_4_6_TITLES)),
        expected_pixels(5, len(FIGURE_4_7_TITLES)),
    ]
    assert set(entries[1]["scenes"]) == {"success", "failure"}


def test_report_links_the_figures_with_captions(report: Path) -> None:
    text = report.read_text()
    assert "## Figures (Figures 4.6 and 4.7 layout)" in text
    assert "![figure_4_6](evaluation_figures/figure_4_6.png)" in text
    assert "![figure_4_7](evaluation_figures/figure_4_7.png)" in text
    assert "**Figure 4.6 (layout).**" in text
    assert "**Figure 4.7 (layout).**" in text
    assert "--sections figures" in section(report)["command"]


def test_figure_4_6_shows_the_most_penetrating_scene_per_count(
    data: Path, gt: GTPipeline, tmp_path: Path
) -> None:
    rendered = figure_4_6(data, gt, tmp_path, seed=3)
    assert rendered.path == tmp_path / "figure_4_6.png"
    test = load_test_scenes(data)
    counts = test.object_counts
    step = gt.predict(test.before, test.push_start, test.push_direction, TABLE_Z, False)
    penetration = metrics.penetration_ratio(step.predicted)
    present = sorted(set(counts.tolist()))
    assert sorted(int(c) for c in rendered.scenes) == present
    assert int((penetration[counts == 3] > 0).sum()) >= 2, "the choice would be untested"
    for count, scene in rendered.scenes.items():
        assert int(counts[scene]) == int(count)
        best = float(penetration[counts == int(count)].max())
        assert float(penetration[scene]) == pytest.approx(best, abs=1e-9)
        assert f"test scene {scene}" in rendered.caption
    assert rendered.pixels == expected_pixels(len(present), len(FIGURE_4_6_TITLES))
    check_png(rendered.path, rendered.pixels)


def test_max_penetration_ties_are_broken_by_the_seed() -> None:
    penetration = torch.tensor([0.0, 5.0, 0.0, 0.0, 1.0, 0.0])
    counts = torch.tensor([2, 2, 3, 3, 3, 3])
    assert max_penetration_scenes(penetration, counts) == {2: 1, 3: 4}
    ties = torch.zeros(6)
    picks = {max_penetration_scenes(ties, counts, seed)[3] for seed in range(20)}
    assert picks <= {2, 3, 4, 5}
    assert len(picks) > 1
    assert max_penetration_scenes(ties, counts, 7) == max_penetration_scenes(ties, counts, 7)


def test_segmentation_scenes_prefer_clean_successes_and_overlapping_failures() -> None:
    iou = torch.tensor([0.95, 0.99, 0.92, 0.30, 0.10, 0.50])
    wrong = torch.tensor([False, False, False, True, False, False])
    overlap = torch.tensor([False, False, False, True, False, True])
    counts = torch.tensor([4, 2, 4, 3, 2, 3])
    # Success: the most objects among clean scenes above SUCCESS_IOU, then the best IoU.
    # Failure: the lowest IoU among scenes whose recognised objects overlap (not scene 4).
    assert choose_segmentation_scenes(iou, wrong, overlap, counts) == (0, 3)
    low = torch.full((3,), SUCCESS_IOU - 0.2) + torch.tensor([0.0, 0.1, 0.05])
    none = torch.zeros(3, dtype=torch.bool)
    # No clean success, no overlap: the best IoU, then the lowest of the others.
    assert choose_segmentation_scenes(low, none, none, torch.tensor([2, 3, 4])) == (1, 0)
