"""Multi-step prediction (evaluation.multistep) on the tiny simulated dataset's sequences and the
bundled dynamics checkpoint."""

from __future__ import annotations

from pathlib import Path

import pytest

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.models.evaluation.multistep import evaluate_multistep, load_sequences
from sqpd.models.pipeline import GTPipeline


@pytest.fixture(scope="module")
def gt(bundled_weights: Path) -> GTPipeline:
    return GTPipeline(load_dynamics(bundled_weights / "dynamics"))


def test_sequences_chain_each_push_onto_the_last(tiny_dataset: Path) -> None:
    seq = load_sequences(tiny_dataset, steps=3)
    assert seq.steps == 3
    assert seq.before.num_scenes >= 1
    assert bool((seq.object_counts >= 2).all())
    with pytest.raises(ValueError, match="steps"):
        load_sequences(tiny_dataset, steps=4)
    with pytest.raises(ValueError, match="steps"):
        load_sequences(tiny_dataset, steps=0)


def test_multistep_first_step_is_the_single_push_prediction(
    tiny_dataset: Path, gt: GTPipeline
) -> None:
    result = evaluate_multistep(tiny_dataset, gt, steps=2)
    table = result["json"]
    assert len(table["GT w/o repulsion"]) == 2
    assert "| 2 |" in result["markdown"]
    seq = load_sequences(tiny_dataset, steps=2)  # the same sequences (clean for 2 pushes)
    step = gt.predict(seq.before, seq.push_starts[0], seq.push_directions[0], TABLE_Z, False)
    direct = per_scene_metrics(step.predicted, seq.truth[0])["position_error"].mean()
    assert table["GT w/o repulsion"][0]["position_error"] == pytest.approx(float(direct))
