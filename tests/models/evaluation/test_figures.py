"""Figures 4.6 and 4.7 of ``sqpd eval`` on a small simulated dataset and the bundled checkpoints:
the PNGs, the report's figures section, the choice of scenes; the footprint outlines they draw."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sqpd.client.sim.dataset_format import TABLE_Z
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
    superquadric_outline,
)
from sqpd.models.evaluation.gt_path import load_test_scenes
from sqpd.models.pipeline import GTPipeline
from sqpd.service.cli import main
from tests.helpers import assert_png, simulate_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Not the shared tiny dataset: the choice of Figure 4.6's scenes is tested only where some
    # predictions penetrate. Seed 0: two of the four 3-object predictions of the thesis-protocol
    # network penetrate (3.8 % and 2.8 %).
    return simulate_dataset(tmp_path_factory.mktemp("push_figures"), seed=0, train=0, val=0,
                            test=12, shard_size=12, object_counts=(2, 3, 4))  # fmt: skip


@pytest.fixture(scope="module")
def gt(bundled_weights: Path) -> GTPipeline:
    # The thesis-protocol network: its predictions penetrate more often than the default one's
    # (0.75 % against 0.20 % on the test split), which the choice test needs.
    repulsion = load_repulsion_config(bundled_weights / "repulsion")
    return GTPipeline(load_dynamics(bundled_weights / "thesis" / "dynamics"), repulsion)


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
    size_4_6 = expected_pixels(rows_4_6, len(FIGURE_4_6_TITLES))
    assert_png(folder / "figure_4_6.png", size_4_6, coloured=1000)
    assert_png(folder / "figure_4_7.png", expected_pixels(5, len(FIGURE_4_7_TITLES)), coloured=1000)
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
    assert_png(rendered.path, rendered.pixels, coloured=1000)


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


@pytest.mark.parametrize(("e2", "yaw"), [(0.2, 0.0), (1.0, 0.7), (0.5, -2.1)])
def test_outline_lies_on_the_superquadric_footprint(e2: float, yaw: float) -> None:
    a1, a2, centre = 0.05, 0.02, (0.4, -0.1, 0.3)
    outline = superquadric_outline((a1, a2, 0.04), e2, centre, yaw, points=200)
    assert outline.shape == (201, 2)
    np.testing.assert_allclose(outline[0], outline[-1])
    c, s = math.cos(yaw), math.sin(yaw)
    local = (outline - np.array(centre[:2])) @ np.array([[c, -s], [s, c]])
    implicit = np.abs(local[:, 0] / a1) ** (2 / e2) + np.abs(local[:, 1] / a2) ** (2 / e2)
    np.testing.assert_allclose(implicit, 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(local).max(axis=0), (a1, a2), rtol=1e-9)
    # The closed curve goes once around the centre: its area is the superellipse's,
    # 4 a1 a2 Γ(1 + e2/2)² / Γ(1 + e2).
    x, y = local[:, 0], local[:, 1]
    area = 0.5 * abs(float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1])))
    exact = 4 * a1 * a2 * math.gamma(1 + e2 / 2) ** 2 / math.gamma(1 + e2)
    assert area == pytest.approx(exact, rel=2e-2)
    if e2 == 0.2:  # nearly a box: corners nearly reach (a1, a2)
        assert (np.abs(local[:, 0]) > 0.85 * a1).any()
        assert (np.abs(local[:, 0] * local[:, 1]) > 0.7 * a1 * a2).any()
