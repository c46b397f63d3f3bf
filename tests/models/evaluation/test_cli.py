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
    assert main([*common, "--sections", "gt"]) == 0
    text = out.read_text()
    for title in ("## GT path", "## R path by segmenter", "## Multi-step prediction"):
        assert title in text
    sections = json.loads(out.with_suffix(".json").read_text())["sections"]
    assert set(sections) == {"gt", "r_path", "multistep"}
    assert "--sections gt" in sections["gt"]["command"]
    assert "--sections steps,r" in sections["multistep"]["command"]
    assert main([*common, "--sections", "tables"]) == 2
    assert "--sections: unknown ['tables']" in capsys.readouterr().err
