"""bench/service.py's in-process breakdown runs on the bundled models and prints every stage,
with wall-clock and CPU columns and the compiled/torch detail rows; about 10 s."""

from __future__ import annotations

import torch

from bench.service import breakdown


def test_the_breakdown_prints_every_stage_with_cpu_time() -> None:
    torch.set_num_threads(1)
    lines = breakdown(repeats=2).splitlines()
    assert lines[0] == "| stage | p50 ms | p50 CPU ms |"
    rows = {cells[0]: cells[1:] for cells in
            ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:])}  # fmt: skip
    assert "dynamics network" in rows
    assert "· the same, torch (upright_snap 0)" in rows
    assert all(float(wall) > 0 and float(cpu) > 0 for wall, cpu in rows.values())
    stages = [float(v[0]) for k, v in rows.items() if not k.startswith(("·", "sum", "core"))]
    # The sum leaves the '·' detail rows out (each cell is rounded, hence the slack).
    assert abs(float(rows["sum of the stages"][0]) - sum(stages)) <= 0.02 * sum(stages) + 0.005
