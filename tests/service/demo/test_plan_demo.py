"""``sqpd demo --task``: one planning episode through a real in-process service and real
MuJoCo, a PNG per push."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sqpd.service.cli import main


@pytest.mark.slow
def test_plan_demo_pushes_until_the_task_holds_and_draws_each_push(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["demo", "--task", "singulate", "--objects", "3", "--plan-candidates", "100",
            "--out", str(tmp_path)]  # fmt: skip
    code = main(args)
    printed = capsys.readouterr().out
    assert "through the in-process service http://127.0.0.1:" in printed
    pushes = re.findall(r"^push (\d+): object", printed, flags=re.MULTILINE)
    assert pushes
    assert [int(p) for p in pushes] == list(range(1, len(pushes) + 1))
    pngs = sorted(tmp_path.glob("sqpd_plan_singulate_step_*.png"))
    assert len(pngs) == len(pushes)
    assert all(p.stat().st_size > 10_000 for p in pngs)
    assert code == (0 if f"the task holds after {len(pushes)} pushes" in printed else 1)
