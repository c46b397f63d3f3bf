"""bench/models.py runs end to end on tiny sizes and prints every row; about 15 s."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.models import OBJECT_COUNTS, PATH_ROWS, SEGMENTATION_ROW, main
from sqpd.client.schema import SEGMENTERS


def table_rows(output: str, title: str) -> list[list[str]]:
    """The cells of the Markdown table under the heading that starts with ``title``."""
    section = output.split(f"## {title}", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("| ")]
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in lines[1:]]


def test_quickest_run_prints_every_row(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    main(
        ["--quick", "--threads", "1", "--scenes", "1", "--points", "256", "--train-steps", "1",
         "--train-batch", "2", "--data", str(tmp_path / "no-dataset")]
    )  # fmt: skip
    output = capsys.readouterr().out
    assert "synthetic" in output

    latency = table_rows(output, "(a)")
    names = {(row[0], row[2]) for row in latency}
    expected = {(name, str(k)) for name in PATH_ROWS for k in OBJECT_COUNTS}
    assert names == expected | {(SEGMENTATION_ROW, "1–4")}
    assert all(float(row[4]) > 0 for row in latency)
    assert all(row[6] == "1.00" for row in latency if row[0].startswith("GT path"))

    segmenters = table_rows(output, "(b)")
    assert [row[0] for row in segmenters] == list(SEGMENTERS)
    assert 0.0 <= float(segmenters[0][6]) <= 1.0

    training = table_rows(output, "(c)")
    assert [row[0] for row in training] == ["dynamics", "segmentation", "recognition"]
    assert all(float(row[6]) > 0 for row in training)
