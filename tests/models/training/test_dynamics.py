"""Dynamics training end to end on a small simulated dataset: the loss falls, resuming is exact,
and the GT-path evaluation of the trained run writes its tables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sqpd.models.checkpoints import read_sidecar
from sqpd.models.evaluation.gt_path import evaluate_gt_path, write_report
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.training.dynamics import DynamicsTrainConfig, previous_records, train_dynamics
from tests.helpers import simulate_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Not the shared tiny dataset: 40 training scenes, so that six epochs lower the loss, and
    # up to four objects per scene, so that a barely trained network's predictions penetrate.
    return simulate_dataset(tmp_path_factory.mktemp("push_train"), seed=3, train=40, val=12,
                            test=12, shard_size=20, object_counts=(2, 4))  # fmt: skip


@pytest.fixture(scope="module")
def dynamics_run(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dyn")
    train_dynamics(DynamicsTrainConfig(data=str(data), out=str(out), epochs=6, batch_size=32))
    return out


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def test_dynamics_training_lowers_the_loss_and_keeps_the_best(dynamics_run: Path) -> None:
    curves = _curves(dynamics_run)
    assert [c["epoch"] for c in curves] == [1, 2, 3, 4, 5, 6]
    assert curves[-1]["train_loss"] < 0.7 * curves[0]["train_loss"]
    sidecar = read_sidecar(dynamics_run / "best")
    best = min(curves, key=lambda c: c["val_position_error_cm"])
    assert sidecar["metrics"]["epoch"] == best["epoch"]
    assert sidecar["data"]["hash"] is not None


def test_resuming_gives_the_same_weights_as_one_run(data: Path, tmp_path: Path) -> None:
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"

    def config(out: Path, stop_after: int | None = None) -> DynamicsTrainConfig:
        return DynamicsTrainConfig(data=str(data), out=str(out), epochs=3, batch_size=32,
                                   stop_after=stop_after)  # fmt: skip

    train_dynamics(config(straight))
    train_dynamics(config(resumed, stop_after=2))
    assert len(_curves(resumed)) == 2
    train_dynamics(config(resumed))
    one = load_file(str(straight / "last.safetensors"))
    two = load_file(str(resumed / "last.safetensors"))
    assert one.keys() == two.keys()
    for key in one:
        assert torch.equal(one[key], two[key]), key


def test_evaluation_writes_the_table_4_1_layout(
    data: Path, dynamics_run: Path, tmp_path: Path
) -> None:
    result = evaluate_gt_path(data, dynamics_run / "best", RepulsionConfig())
    write_report(result, tmp_path / "EVALUATION.md", "sqpd eval (test)")
    text = (tmp_path / "EVALUATION.md").read_text()
    assert "| Total | no motion |" in text
    assert "ours with repulsion" in text
    stored = json.loads((tmp_path / "EVALUATION.json").read_text())
    rows = stored["sections"]["gt"]["json"]["rows"]
    methods = {r["method"] for r in rows}
    assert methods == {"no motion", "ours w/o repulsion", "ours with repulsion",
                       "ours + MuJoCo depenetration",
                       "ours + minimum-translation separation"}  # fmt: skip


def test_bad_training_settings_fail_clearly(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="data"):
        DynamicsTrainConfig(data=str(tmp_path), out=str(tmp_path / "x"))
    with pytest.raises(ValueError, match="epochs"):
        DynamicsTrainConfig(data=str(tmp_path), out=str(tmp_path / "x"), epochs=0)


def test_previous_records_pair_consecutive_pushes_of_one_scene() -> None:
    scene = torch.tensor([5, 5, 5, 6, 7, 7])
    step = torch.tensor([0, 1, 2, 0, 0, 2])  # scene 7's push 1 was not clean
    assert previous_records(scene, step).tolist() == [-1, 0, 1, -1, -1, -1]


def test_contact_noise_and_rollout_training_runs_and_learns(tmp_path: Path) -> None:
    # Scenes of three pushes, so that the two-step term has pairs to train on.
    data = simulate_dataset(tmp_path / "seq", seed=4, train=12, val=4, test=0, train_pushes=3,
                            sizes="fresh", shard_size=12, object_counts=(2, 3))  # fmt: skip
    config = DynamicsTrainConfig(data=str(data), out=str(tmp_path / "run"), epochs=4,
                                 batch_size=16, contact_features=True, input_noise=0.001,
                                 rollout_weight=1.0, rollout_scenes=8)  # fmt: skip
    train_dynamics(config)
    curves = _curves(tmp_path / "run")
    assert curves[-1]["train_loss"] < curves[0]["train_loss"]
    sidecar = read_sidecar(tmp_path / "run" / "best")
    assert sidecar["architecture"]["config"]["contact_features"] is True
    assert sidecar["metrics"]["train"]["rollout_weight"] == 1.0


def test_rollout_needs_multi_push_scenes(data: Path, tmp_path: Path) -> None:
    config = DynamicsTrainConfig(data=str(data), out=str(tmp_path / "x"), epochs=1,
                                 rollout_weight=1.0)  # fmt: skip
    with pytest.raises(ValueError, match="--train-pushes"):
        train_dynamics(config)


def test_init_starts_from_a_checkpoint_of_the_same_architecture(
    data: Path, dynamics_run: Path, tmp_path: Path
) -> None:
    best = str(dynamics_run / "best")
    config = DynamicsTrainConfig(data=str(data), out=str(tmp_path / "tuned"), epochs=1,
                                 batch_size=32, lr=1e-12, init=best)  # fmt: skip
    train_dynamics(config)
    start = load_file(str(dynamics_run / "best.safetensors"))
    tuned = load_file(str(tmp_path / "tuned" / "last.safetensors"))
    key = "position_head.layers.0.weight"
    torch.testing.assert_close(tuned[f"model.{key}"], start[key], atol=1e-6, rtol=0.0)
    other = DynamicsTrainConfig(data=str(data), out=str(tmp_path / "other"), epochs=1,
                                contact_features=True, init=best)  # fmt: skip
    with pytest.raises(ValueError, match="architecture"):
        train_dynamics(other)
