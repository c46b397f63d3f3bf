"""``sqpd eval`` by sections on the tiny simulated dataset and the bundled checkpoints: each run
replaces the sections it computed and keeps the others."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.service.cli import main


def test_eval_cli_writes_sections_and_keeps_the_others(
    tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "EVALUATION.md"
    common = ["eval", "--data", str(tiny_dataset), "--out", str(out), "--limit", "4"]
    assert main([*common, "--sections", "steps,r", "--steps", "2",
                 "--segmenters", "ground-truth,euclidean"]) == 0  # fmt: skip
    assert main([*common, "--sections", "gt", "--resim-draws", "1", "--resim-workers", "1"]) == 0
    text = out.read_text()
    assert "MuJoCo re-simulation, friction unknown (1 draws)" in text
    assert "| pushed (cm) | others (cm) |" in text
    for title in ("## GT path", "## R path by segmenter", "## Multi-step prediction"):
        assert title in text
    sections = json.loads(out.with_suffix(".json").read_text())["sections"]
    assert set(sections) == {"gt", "r_path", "multistep"}
    assert "--sections gt" in sections["gt"]["command"]
    assert "--sections steps,r" in sections["multistep"]["command"]
    assert main([*common, "--sections", "tables"]) == 2
    assert "--sections: unknown ['tables']" in capsys.readouterr().err


def test_ablation_section_lists_every_run(
    tiny_dataset: Path, bundled_weights: Path, tmp_path: Path
) -> None:
    import shutil

    torch.set_num_threads(1)
    runs = tmp_path / "runs"
    for name in ("01-base", "02-same"):
        (runs / name).mkdir(parents=True)
        for suffix in (".safetensors", ".json"):
            shutil.copy(bundled_weights / f"dynamics{suffix}", runs / name / f"best{suffix}")
    out = tmp_path / "EVALUATION.md"
    assert main(["eval", "--fresh-data", str(tiny_dataset), "--ablation", str(runs), "--out",
                 str(out), "--sections", "ablation"]) == 0  # fmt: skip
    rows = json.loads(out.with_suffix(".json").read_text())["sections"]["ablation"]["json"]["rows"]
    assert [r["run"] for r in rows] == ["01-base", "02-same"]
    assert rows[0]["position_error"] == rows[1]["position_error"] > 0.0
    assert "(first run)" in out.read_text()
    assert "(same flags)" in out.read_text()
