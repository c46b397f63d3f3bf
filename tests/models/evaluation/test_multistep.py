"""`sqpd eval` beyond the GT table: the R path by segmenter and multi-step prediction, on a
small simulated dataset and the bundled checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.models.checkpoints import load_dynamics, load_recognition, load_segmentation
from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.models.evaluation.multistep import evaluate_multistep, load_sequences
from sqpd.models.evaluation.r_path import evaluate_r_path
from sqpd.models.pipeline import GTPipeline
from sqpd.service.cli import main

WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "weights"


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("push_sections")
    generate(GenerateConfig(out=out, seed=11, train=2, val=2, test=8, sequences=6,
                            sequence_length=3, shard_size=8, object_counts=(2, 3),
                            progress=False))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def gt() -> GTPipeline:
    return GTPipeline(load_dynamics(WEIGHTS / "dynamics"))


def test_sequences_chain_each_push_onto_the_last(data: Path) -> None:
    seq = load_sequences(data, steps=3)
    assert seq.steps == 3
    assert seq.before.num_scenes >= 1
    assert bool((seq.object_counts >= 2).all())
    with pytest.raises(ValueError, match="steps"):
        load_sequences(data, steps=4)
    with pytest.raises(ValueError, match="steps"):
        load_sequences(data, steps=0)


def test_multistep_first_step_is_the_single_push_prediction(data: Path, gt: GTPipeline) -> None:
    result = evaluate_multistep(data, gt, steps=2)
    table = result["json"]
    assert len(table["GT w/o repulsion"]) == 2
    assert "| 2 |" in result["markdown"]
    seq = load_sequences(data, steps=2)  # the same sequences (clean for 2 pushes)
    step = gt.predict(seq.before, seq.push_starts[0], seq.push_directions[0], TABLE_Z, False)
    direct = per_scene_metrics(step.predicted, seq.truth[0])["position_error"].mean()
    assert table["GT w/o repulsion"][0]["position_error"] == pytest.approx(float(direct))


def test_r_path_rows_per_segmenter(data: Path, gt: GTPipeline) -> None:
    result = evaluate_r_path(
        data,
        gt,
        load_segmentation(WEIGHTS / "segmentation"),
        load_recognition(WEIGHTS / "recognition"),
        ("ground-truth", "learned", "refined", "euclidean"),
        chunk=3,
    )
    rows = {(r["objects"], r["method"]): r for r in result["json"]["rows"]}
    truth = rows[("Total", "ground-truth with repulsion")]
    assert truth["mean_iou"] == pytest.approx(1.0)
    assert truth["wrong_count"] == 0.0
    assert rows[("Total", "euclidean w/o repulsion")]["mean_iou"] > 0.8
    for name in ("learned", "refined", "euclidean"):
        without = rows[("Total", f"{name} w/o repulsion")]
        with_ = rows[("Total", f"{name} with repulsion")]
        assert without["mean_iou"] == with_["mean_iou"]  # same segmentation, two predictions
        assert 0.0 < without["flow_error"] < 10.0
    assert "| Total | ground-truth w/o repulsion |" in result["markdown"]


def test_eval_cli_writes_sections_and_keeps_the_others(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "EVALUATION.md"
    common = ["eval", "--data", str(data), "--out", str(out), "--limit", "4"]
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
