"""The closed loop (evaluation.closed_loop) on the tiny simulated dataset's sequences, with the
bundled dynamics and recognition checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sqpd.models.checkpoints import load_dynamics, load_recognition
from sqpd.models.evaluation.closed_loop import (
    GROUND_TRUTH,
    covering_segments,
    evaluate_closed_loop,
    load_loop_sequences,
)
from sqpd.models.pipeline import GTPipeline


def test_each_step_starts_from_the_scene_the_last_push_left(tiny_dataset: Path) -> None:
    seq = load_loop_sequences(tiny_dataset, steps=3)
    assert seq.steps == 3
    for k in range(1, 3):
        before, last = seq.before[k], seq.after[k - 1]
        assert torch.allclose(before.positions[before.mask], last.positions[last.mask])
        assert not torch.equal(seq.clouds[k], seq.clouds[k - 1])  # re-observed
    assert bool(seq.visible.sum(-1).ge(1).all())


def test_covering_segments_miss_merged_and_split_objects() -> None:
    truth = torch.tensor([[0] * 10 + [1] * 10 + [2] * 30])
    merged = torch.tensor([[5] * 10 + [3] * 40])  # objects 1 and 2 in segment 3: IoU 0.25, 0.75
    assert covering_segments(merged, truth, 3).tolist() == [[5, -1, 3]]
    split = torch.tensor([[0] * 3 + [1] * 7 + [2] * 10 + [4] * 30])  # object 0 split 3 / 7
    assert covering_segments(split, truth, 3).tolist() == [[1, 2, 4]]
    shattered = torch.tensor([[0] * 3 + [1] * 3 + [6] * 4 + [2] * 10 + [4] * 30])  # 3 / 3 / 4
    assert covering_segments(shattered, truth, 3).tolist() == [[-1, 2, 4]]


def test_the_loop_table_scores_every_step_against_the_ground_truth_loop(
    tiny_dataset: Path, bundled_weights: Path
) -> None:
    torch.set_num_threads(1)
    gt = GTPipeline(load_dynamics(bundled_weights / "dynamics"))
    recognition = load_recognition(bundled_weights / "recognition")
    result = evaluate_closed_loop(tiny_dataset, gt, recognition, None, ("euclidean",), steps=3)
    table = result["json"]["loops"]
    assert list(table) == [GROUND_TRUTH, "euclidean", "euclidean + prior"]
    for loop, rows in table.items():
        assert len(rows) == 3
        for row in rows:
            assert row["flow_error"] >= 0
            if loop == GROUND_TRUTH:
                assert row["flow_ratio"] == pytest.approx(1.0)
                assert row["identity_kept"] is None
            else:
                assert 0 <= row["identity_kept"] <= 100
        kept = [row["identity_kept"] for row in rows if row["identity_kept"] is not None]
        assert kept == sorted(kept, reverse=True)  # an identity once lost stays lost
    # The first step has no prior: the loops without and with it agree there.
    assert table["euclidean"][0] == table["euclidean + prior"][0]
    assert "| euclidean + prior | 1 |" in result["markdown"]
