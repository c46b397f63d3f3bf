"""The planner on the bundled dynamics checkpoint: what it answers, seeded reproducibility,
the cut at the first non-improving step, and the cross-entropy rounds."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import torch

from sqpd.models.checkpoints import load_dynamics
from sqpd.models.pipeline import GTPipeline
from sqpd.models.planning import MoveGoal, PlanBudget, Planner, PlanTask, random_push
from sqpd.models.planning.collision import pusher_collides
from sqpd.models.scene import SceneBatch, SceneObjects

TABLE = 0.243


@pytest.fixture(scope="module")
def planner(bundled_weights: Path) -> Planner:
    torch.set_num_threads(1)
    return Planner(GTPipeline(load_dynamics(bundled_weights / "dynamics")))


def _packed() -> SceneBatch:
    """Three boxes 1 cm apart in a row, 6 cm tall."""
    sizes = torch.tensor([[0.025, 0.03, 0.03]] * 3)
    positions = torch.tensor([[0.35, 0.0, 0.0], [0.41, 0.0, 0.0], [0.47, 0.0, 0.0]])
    positions[:, 2] = TABLE + sizes[:, 2]
    quaternions = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 3)
    objects = SceneObjects(sizes, torch.full((3, 2), 0.2), positions, quaternions)
    return SceneBatch.from_list([objects])


def test_singulation_plan_ranks_pushes_that_separate(planner: Planner) -> None:
    scene = _packed()
    task = PlanTask(singulate=0.09)
    result = planner.plan(scene, TABLE, task, PlanBudget(candidates=120, horizon=1, seed=3))
    assert not result.holds_now
    assert result.score_now < 0
    assert result.sampled == 120
    assert 0 < result.collided < 120
    # equal pushes are predicted once: fewer predictions than collision-free candidates
    assert 0 < result.predictions < 120 - result.collided
    pushes = [(s.starts.tolist(), s.directions.tolist()) for s in result.sequences]
    assert len({str(p) for p in pushes}) == len(pushes)
    values = [s.value for s in result.sequences]
    assert len(values) == 5
    assert values == sorted(values, reverse=True)
    assert values[0] > result.score_now  # the best push separates the row
    best = result.sequences[0]
    assert best.positions.shape == (1, 3, 3)
    assert best.quaternions.shape == (1, 3, 4)
    start = best.starts[0]
    assert not bool(pusher_collides(scene, start[None], best.directions[0][None])[0])
    assert set(result.seconds) >= {"sample", "collision", "predict", "score", "total"}


def test_a_seeded_plan_is_reproducible(planner: Planner) -> None:
    scene, task = _packed(), PlanTask(move=MoveGoal(1, (0.41, 0.08)))
    budget = PlanBudget(candidates=60, horizon=2, seed=11)
    a = planner.plan(scene, TABLE, task, budget)
    b = planner.plan(scene, TABLE, task, budget)
    c = planner.plan(scene, TABLE, task, PlanBudget(candidates=60, horizon=2, seed=12))
    assert [s.value for s in a.sequences] == [s.value for s in b.sequences]
    for x, y in zip(a.sequences, b.sequences, strict=True):
        assert torch.equal(x.starts, y.starts)
        assert torch.equal(x.positions, y.positions)
    assert [s.starts.tolist() for s in a.sequences] != [s.starts.tolist() for s in c.sequences]


def test_sequences_are_cut_at_the_first_step_that_does_not_improve(planner: Planner) -> None:
    scene, task = _packed(), PlanTask(move=MoveGoal(0, (0.30, 0.10), tolerance=0.005))
    result = planner.plan(scene, TABLE, task, PlanBudget(candidates=80, horizon=3, seed=0,
                                                         top=20))  # fmt: skip
    lengths = [len(s.scores) for s in result.sequences]
    assert max(lengths) <= 3
    assert min(lengths) >= 1
    assert any(n > 1 for n in lengths)
    for sequence in result.sequences:
        scores = sequence.scores.tolist()
        assert all(b > a for a, b in itertools.pairwise(scores))
    # rollouts stop early: fewer predictions than sequences × horizon
    assert result.predictions < 3 * (result.sampled - result.collided)


def test_cem_rounds_and_without_repulsion(planner: Planner) -> None:
    scene, task = _packed(), PlanTask(move=MoveGoal(2, (0.55, 0.05)))
    shooting = planner.plan(scene, TABLE, task, PlanBudget(candidates=40, seed=2))
    refined = planner.plan(scene, TABLE, task, PlanBudget(candidates=40, seed=2,
                                                          cem_iterations=2))  # fmt: skip
    assert refined.sampled == 120
    # the first round is the same draw, so the refined answer is at least as good
    assert refined.sequences[0].value >= shooting.sequences[0].value
    plain = planner.plan(scene, TABLE, task, PlanBudget(candidates=40, seed=2, repulsion=False))
    assert plain.sequences[0].positions.shape == shooting.sequences[0].positions.shape


def test_random_push_is_collision_free_and_plan_refuses_batches(planner: Planner) -> None:
    scene = _packed()
    push = random_push(scene, TABLE, torch.Generator().manual_seed(0))
    assert push is not None
    assert not bool(pusher_collides(scene, push[0][None], push[1][None])[0])
    with pytest.raises(ValueError, match="one scene"):
        planner.plan(SceneBatch.cat([scene, scene]), TABLE, PlanTask(singulate=0.1),
                     PlanBudget(candidates=4))  # fmt: skip
