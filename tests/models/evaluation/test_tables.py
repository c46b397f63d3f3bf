"""Metric tables: aggregation by object count and the Table 4.1 layout in Markdown and JSON."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch import Tensor

from sqpd.models.evaluation import tables


def synthetic() -> tuple[dict[str, Tensor], Tensor]:
    counts = torch.tensor([2, 2, 3, 4, 4, 4, 5])
    per_scene = {
        "position_error": torch.tensor([1.0, 3.0, 2.0, 4.0, 5.0, 6.0, 100.0]),
        "orientation_error": torch.tensor([math.nan, 2.0, math.nan, 1.0, 3.0, math.nan, 7.0]),
        "penetration_ratio": torch.tensor([0.5, 1.5, 1.0, 2.0, 2.0, 2.0, 9.0]),
    }
    return per_scene, counts


def test_aggregate_by_object_count_matches_hand_computation() -> None:
    per_scene, counts = synthetic()
    table = tables.aggregate_by_object_count(per_scene, counts)
    assert [r.label for r in table.rows] == ["2", "3", "4", "Total"]
    assert [r.scenes for r in table.rows] == [2, 1, 3, 6]  # the 5-object scene is left out
    pos = [r.values["position_error"] for r in table.rows]
    assert pos == pytest.approx([2.0, 2.0, 5.0, 21.0 / 6.0])  # Total: mean over scenes
    ori = [r.values["orientation_error"] for r in table.rows]
    assert ori[0] == pytest.approx(2.0)
    assert math.isnan(ori[1])
    assert ori[2:] == pytest.approx([2.0, 2.0])
    assert [r.defined["orientation_error"] for r in table.rows] == [1, 0, 2, 3]
    pen = [r.values["penetration_ratio"] for r in table.rows]
    assert pen == pytest.approx([1.0, 1.0, 2.0, 9.0 / 6.0])
    groups = tables.aggregate_by_object_count(per_scene, counts, total="groups").row("Total")
    assert groups.values["position_error"] == pytest.approx(3.0)  # (2 + 2 + 5) / 3
    assert groups.values["orientation_error"] == pytest.approx(2.0)  # empty group left out
    assert groups.values["penetration_ratio"] == pytest.approx(4.0 / 3.0)


def test_aggregate_validates_arguments() -> None:
    per_scene, counts = synthetic()
    with pytest.raises(ValueError, match="object_counts"):
        tables.aggregate_by_object_count(per_scene, counts.double())
    with pytest.raises(ValueError, match="position_error"):
        tables.aggregate_by_object_count({"position_error": torch.zeros(3)}, counts)


def test_markdown_has_the_table_4_1_layout() -> None:
    per_scene, counts = synthetic()
    baseline = tables.aggregate_by_object_count(per_scene, counts)
    better = tables.aggregate_by_object_count({k: v / 2 for k, v in per_scene.items()}, counts)
    text = tables.to_markdown([baseline, better])
    lines = text.splitlines()
    assert lines[0] == (
        "| Objects # | METHOD | Position error (cm) | Orientation error (°) "
        "| Penetration ratio (%) |"
    )
    assert lines[1] == "| :---: | :---: | :---: | :---: | :---: |"
    assert lines[2:] == [
        "| 2 | w/o repulsion | 2.000 | 2.000 | 1.000 |",
        "|  | with repulsion | 1.000 | 1.000 | 0.500 |",
        "| 3 | w/o repulsion | 2.000 | – | 1.000 |",
        "|  | with repulsion | 1.000 | – | 0.500 |",
        "| 4 | w/o repulsion | 5.000 | 2.000 | 2.000 |",
        "|  | with repulsion | 2.500 | 1.000 | 1.000 |",
        "| Total | w/o repulsion | 3.500 | 2.000 | 1.500 |",
        "|  | with repulsion | 1.750 | 1.000 | 0.750 |",
    ]
    bold = tables.to_markdown([baseline, better], bold_best=True).splitlines()
    assert bold[3] == "|  | with repulsion | **1.000** | **1.000** | **0.500** |"
    same = tables.to_markdown([baseline, baseline], bold_best=True)
    assert "**" not in same  # ties are not bolded
    flow = tables.to_markdown(
        [
            tables.aggregate_by_object_count(
                {
                    "flow_error": per_scene["position_error"],
                    "penetration_ratio": per_scene["penetration_ratio"],
                },
                counts,
            )
        ],
        methods=["R-SQPD-Net"],
        columns=tables.TABLE_4_2_COLUMNS,
    )
    assert (
        flow.splitlines()[0] == "| Objects # | METHOD | Flow error (cm) | Penetration ratio (%) |"
    )
    with pytest.raises(ValueError, match="methods"):
        tables.to_markdown([baseline])
    with pytest.raises(ValueError, match="flow_error"):
        tables.to_markdown([baseline, better], columns=tables.TABLE_4_2_COLUMNS)


def test_json_round_trip() -> None:
    per_scene, counts = synthetic()
    table = tables.aggregate_by_object_count(per_scene, counts)
    data = json.loads(tables.to_json([table, table]))
    rows = data["rows"]
    assert [(r["objects"], r["method"]) for r in rows[:3]] == [
        ("2", "w/o repulsion"),
        ("2", "with repulsion"),
        ("3", "w/o repulsion"),
    ]
    assert rows[2]["orientation_error"] is None  # no box in the 3-object scene
    assert rows[6]["position_error"] == pytest.approx(3.5)
    assert rows[6]["scenes"] == 6
    assert rows[6]["defined"]["orientation_error"] == 3
