"""``sqpd eval --ray``: the GT table with its re-simulation row computed by Ray tasks on a
2-node cluster on loopback equals the local run's, number for number. Skipped when the 'ray'
extra is not installed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.service.cli import main

pytestmark = pytest.mark.slow


def _gt_section(out: Path) -> dict[str, object]:
    section: dict[str, object] = json.loads(out.with_suffix(".json").read_text())["sections"]["gt"]
    return section


def test_eval_on_ray_reproduces_the_gt_table(
    two_node_ray: str, tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch.set_num_threads(1)
    common = ["eval", "--data", str(tiny_dataset), "--sections", "gt", "--limit", "8",
              "--resim-draws", "2", "--threads", "1"]  # fmt: skip
    local, on_ray = tmp_path / "local.md", tmp_path / "ray.md"
    assert main([*common, "--resim-workers", "1", "--out", str(local)]) == 0
    assert main([*common, "--ray", two_node_ray, "--out", str(on_ray)]) == 0
    expected, got = _gt_section(local), _gt_section(on_ray)
    assert "MuJoCo re-simulation, friction unknown (2 draws)" in str(expected["markdown"])
    assert got["json"] == expected["json"]
    assert got["markdown"] == expected["markdown"]
    # --ray without a re-simulation row to spread is refused, naming the flags.
    capsys.readouterr()
    assert main([*common, "--resim-draws", "0", "--ray", two_node_ray, "--out", str(on_ray)]) == 2
    assert "--ray spreads the re-simulation row" in capsys.readouterr().err
