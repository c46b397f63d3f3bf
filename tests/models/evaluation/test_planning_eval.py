"""The closed-loop planning evaluation in real MuJoCo: episodes are seeded and do not hold at
the start, a push changes the simulated scene, and ``sqpd eval --sections plan`` writes its
table (one tiny run on the bundled checkpoint, 40 candidates per decision)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sqpd.client.sim.world import Physics, PhysicsParams
from sqpd.models.evaluation.planning import draw_episode, perceive, play, random_policy
from sqpd.service.cli import main


def test_episodes_are_seeded_upright_and_open() -> None:
    a, b = draw_episode("singulate", 3, 11), draw_episode("singulate", 3, 11)
    assert np.array_equal(a.positions, b.positions)
    assert draw_episode("move", 3, 12).task.move is not None
    physics = Physics.build(a.objects, PhysicsParams())
    physics.set_poses(a.positions, a.quaternions)
    scene = perceive(a.objects, physics)
    assert scene.counts.tolist() == [3]
    assert torch.equal(scene.quaternions[0, :, :2], torch.zeros(3, 2))  # yaw only
    assert not bool(a.task.holds(scene.positions, scene.quaternions, scene.mask)[0])


def test_random_pushes_move_the_simulated_objects_reproducibly() -> None:
    episode = draw_episode("move", 2, 3)
    first, second = play(episode, random_policy, 2), play(episode, random_policy, 2)
    assert (first.success, first.pushes) == (second.success, second.pushes)
    assert first.pushes >= 1
    assert len(first.decision_seconds) == first.pushes


def test_the_r_path_plans_on_a_stricter_task() -> None:
    from sqpd.models.evaluation.planning import stricter
    from sqpd.models.planning import MoveGoal, PlanTask

    task = PlanTask(
        move=MoveGoal(1, (0.4, 0.0), tolerance=0.03), singulate=0.1, bounds=(0, 0, 1, 1)
    )
    strict = stricter(task, 0.01)
    assert strict.singulate == pytest.approx(0.11)
    assert strict.move is not None
    assert strict.move.tolerance == pytest.approx(0.02)
    assert (strict.move.target, strict.move.position, strict.bounds) == (1, (0.4, 0.0), task.bounds)
    # a pair 10.5 cm apart holds the task, not the stricter one
    positions = torch.tensor([[[0.3, 0.0, 0.3], [0.405, 0.0, 0.3]]])
    quaternions = torch.tensor([[[0.0, 0.0, 0.0, 1.0]] * 2])
    mask = torch.ones(1, 2, dtype=torch.bool)
    assert bool(task.holds(positions, quaternions, mask)[0])
    assert not bool(strict.holds(positions, quaternions, mask)[0])


def test_eval_plan_section_writes_its_table(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "EVALUATION.md"
    args = ["eval", "--sections", "plan", "--out", str(out), "--plan-episodes", "1",
            "--plan-objects", "2", "--plan-candidates", "40", "--threads", "1"]  # fmt: skip
    assert main(args) == 0
    stored = json.loads(out.with_suffix(".json").read_text())["sections"]["plan"]
    rows = stored["json"]["rows"]
    assert stored["json"]["threads"] == 1
    assert stored["machine"].endswith(", 1 torch thread")  # as requested, whatever numba left
    policies = {r["policy"] for r in rows}
    assert policies == {"ours, repulsion", "ours, no repulsion", "random pushes"}
    assert {r["task"] for r in rows} == {"singulate", "move"}
    assert "## Closed-loop push planning in MuJoCo" in out.read_text()


def test_eval_plan_section_r_path_rows(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    out = tmp_path / "EVALUATION.md"
    args = ["eval", "--sections", "plan", "--out", str(out), "--plan-episodes", "1",
            "--plan-objects", "2", "--plan-tasks", "singulate", "--plan-candidates", "40",
            "--plan-r-path", "--plan-prior", "both", "--threads", "1"]  # fmt: skip
    assert main(args) == 0
    stored = json.loads(out.with_suffix(".json").read_text())["sections"]["plan"]
    r_rows = {r["policy"] for r in stored["json"]["rows"] if "R path" in r["policy"]}
    assert r_rows == {
        f"ours, {name}, R path (camera{prior})"
        for name in ("repulsion", "no repulsion")
        for prior in ("", ", prior")
    }
    assert "segmenter `contact`" in stored["notes"]


def test_the_camera_view_recognises_the_objects_and_keeps_the_move_target(
    bundled_weights: Path,
) -> None:
    from sqpd.models.checkpoints import load_recognition
    from sqpd.models.evaluation.planning import LastStep, camera_view
    from sqpd.models.pipeline import RPipeline
    from sqpd.models.segmenters import make_segmenter

    torch.set_num_threads(1)
    recogniser = RPipeline(make_segmenter("contact", None),
                           load_recognition(bundled_weights / "recognition"), None)  # fmt: skip
    episode = draw_episode("move", 2, 4)
    physics = Physics.build(episode.objects, PhysicsParams())
    physics.set_poses(episode.positions, episode.quaternions)
    truth = perceive(episode.objects, physics)
    assert episode.task.move is not None
    true_xy = truth.positions[0, episode.task.move.target, :2]
    view = camera_view(recogniser, prior=True)
    seen = view(physics, truth, episode.task, 0, None)
    assert seen is not None
    scene, task = seen
    assert int(scene.counts[0]) == 2
    assert task.move is not None
    # the recognised target lies near the true one (within its size)
    assert float((scene.positions[0, task.move.target, :2] - true_xy).norm()) < 0.05
    # the next look, against the last prediction (here: the scene as seen, its slots
    # reversed), follows the target by its identity, not by the true position
    flipped = scene.permute_objects(torch.tensor([1, 0]))
    moved = replace(task, move=replace(task.move, target=1 - task.move.target))
    again = view(physics, truth, episode.task, 1, LastStep(moved, flipped))
    assert again is not None
    assert again[1].move is not None
    followed = again[0].positions[0, again[1].move.target, :2]
    assert float((followed - true_xy).norm()) < 0.05
    assert again[1].move.target == 1 - task.move.target  # slots in the prior's order
