"""The planner's parts without a network: candidate pushes, the pusher's collision check and
the task scores, on hand-made scenes whose answers follow from the geometry."""

from __future__ import annotations

import math

import pytest
import torch

from sqpd.models.planning.candidates import (
    HEIGHT_STEP,
    START_CLEARANCE,
    START_OFFSETS,
    TIP_ABOVE_TABLE,
    allowed_levels,
    built_levels,
    push_starts,
    uniform_choices,
)
from sqpd.models.planning.collision import pusher_collides
from sqpd.models.planning.tasks import BOUNDS_WEIGHT, MoveGoal, PlanTask
from sqpd.models.scene import SceneBatch, SceneObjects

TABLE = 0.243


def _scene(*objects: tuple[tuple[float, float, float], tuple[float, float], float]) -> SceneBatch:
    """One scene of upright boxes: (half-lengths, (x, y), yaw) each, resting on the table."""
    sizes = torch.tensor([o[0] for o in objects], dtype=torch.float64)
    xy = torch.tensor([o[1] for o in objects], dtype=torch.float64)
    yaw = torch.tensor([o[2] for o in objects], dtype=torch.float64)
    positions = torch.cat([xy, (TABLE + sizes[:, 2])[:, None]], -1)
    zeros = torch.zeros_like(yaw)
    quaternions = torch.stack([zeros, zeros, torch.sin(yaw / 2), torch.cos(yaw / 2)], -1)
    exponents = torch.full((len(objects), 2), 0.2, dtype=torch.float64)
    return SceneBatch.from_list([SceneObjects(sizes, exponents, positions, quaternions)])


def test_push_starts_follow_the_official_sampler() -> None:
    scene = _scene(((0.03, 0.04, 0.05), (0.4, 0.1), 0.0), ((0.02, 0.02, 0.012), (0.5, 0.0), 0.0))
    state = scene.select(torch.zeros(4, dtype=torch.long))
    target = torch.tensor([0, 0, 0, 1])
    direction = torch.tensor([0, 2, 5, 4])
    level = torch.tensor([0, 1, 1, 1])
    offset = torch.tensor([0, 3, 1, 2])
    start, unit = push_starts(state, target, direction, level, offset, TABLE)
    for i in range(4):
        angle = int(direction[i]) * math.pi / 4
        assert unit[i].tolist() == pytest.approx([math.cos(angle), math.sin(angle), 0.0])
        centre = scene.positions[0, int(target[i])]
        half = float(scene.sizes[0, int(target[i]), :2].min())
        distance = math.ceil(round(100 * half, 6)) / 100 + START_CLEARANCE
        distance += START_OFFSETS[int(offset[i])]
        planar = centre[:2] - start[i, :2]
        assert float(planar.norm()) == pytest.approx(distance)
        assert float(planar @ unit[i, :2]) == pytest.approx(distance)  # aims through the centre
    # object 0 is 10 cm tall: level 1 is allowed; object 1 is 2.4 cm tall: only level 0
    assert allowed_levels(scene, TABLE)[0].tolist() == [1, 0]
    assert float(start[1, 2]) == pytest.approx(TABLE + TIP_ABOVE_TABLE + HEIGHT_STEP)
    assert float(start[3, 2]) == pytest.approx(TABLE + TIP_ABOVE_TABLE)
    assert built_levels(start, TABLE).tolist() == [0, 1, 1, 0]


def test_uniform_choices_are_seeded_and_cover_every_choice() -> None:
    a = uniform_choices(3, 400, 2, torch.Generator().manual_seed(4))
    b = uniform_choices(3, 400, 2, torch.Generator().manual_seed(4))
    c = uniform_choices(3, 400, 2, torch.Generator().manual_seed(5))
    assert torch.equal(a.target, b.target)
    assert torch.equal(a.offset, b.offset)
    assert not torch.equal(a.direction, c.direction)
    assert set(a.target.flatten().tolist()) == {0, 1, 2}
    assert set(a.direction.flatten().tolist()) == set(range(8))


def test_the_pusher_collides_where_it_comes_down_on_an_object() -> None:
    scene = _scene(((0.03, 0.03, 0.05), (0.4, 0.0), 0.0), ((0.02, 0.02, 0.10), (0.33, 0.0), 0.0))
    state = scene.select(torch.zeros(4, dtype=torch.long))
    z = TABLE + TIP_ABOVE_TABLE
    start = torch.tensor(
        [
            [0.41, 0.0, z],  # inside object 0
            [0.40, -0.075, z],  # 4.5 cm clear of object 0, nothing behind: free
            [0.355, 0.0, z],  # between the two: the tall object 1 is 1.5 cm behind the tip
            [0.40, 0.15, z],  # far from everything
        ],
        dtype=torch.float64,
    )
    direction = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0], [0, -1.0, 0]],
                             dtype=torch.float64)  # fmt: skip
    hit = pusher_collides(state, start, direction)
    assert hit.tolist() == [True, False, True, False]
    # the same start with object 1 gone: the leaning shaft is free
    alone = _scene(((0.03, 0.03, 0.05), (0.4, 0.0), 0.0))
    assert not bool(pusher_collides(alone, start[2:3], direction[2:3])[0])


def test_move_score_and_success() -> None:
    task = PlanTask(move=MoveGoal(1, (0.5, 0.1), tolerance=0.02, yaw=0.5, yaw_tolerance=0.1))
    scene = _scene(((0.02, 0.02, 0.02), (0.3, 0.0), 0.0), ((0.02, 0.03, 0.02), (0.5, 0.115), 0.45))
    args = (scene.positions, scene.quaternions, scene.mask)
    assert float(task.score(*args)[0]) == pytest.approx(-(0.015 + 0.05 * 0.05))
    assert bool(task.holds(*args)[0])
    farther = PlanTask(move=MoveGoal(1, (0.5, 0.1), tolerance=0.01))
    assert not bool(farther.holds(*args)[0])
    turned = PlanTask(move=MoveGoal(1, (0.5, 0.1), yaw=-0.5, yaw_tolerance=0.5))
    assert not bool(turned.holds(*args)[0])


def test_singulation_sums_the_shortfall_of_every_pair_and_bounds_cost() -> None:
    scene = _scene(
        ((0.02, 0.02, 0.02), (0.40, 0.0), 0.0),
        ((0.02, 0.02, 0.02), (0.45, 0.0), 0.0),
        ((0.02, 0.02, 0.02), (0.40, 0.08), 0.0),
    )
    args = (scene.positions, scene.quaternions, scene.mask)
    task = PlanTask(singulate=0.07)
    short = 0.05 - 0.07  # pair (0, 1); the pairs with object 2 are 8 and 9.4 cm apart
    assert float(task.score(*args)[0]) == pytest.approx(short)
    assert not bool(task.holds(*args)[0])
    assert bool(PlanTask(singulate=0.05 - 1e-9).holds(*args)[0])
    bounded = PlanTask(singulate=0.05 - 1e-9, bounds=(0.3, -0.1, 0.44, 0.1))
    assert float(bounded.score(*args)[0]) == pytest.approx(-BOUNDS_WEIGHT * 0.01)
    assert not bool(bounded.holds(*args)[0])
    both = PlanTask(move=MoveGoal(0, (0.40, 0.0)), singulate=0.07, move_weight=2.0,
                    singulate_weight=0.5)  # fmt: skip
    assert float(both.score(*args)[0]) == pytest.approx(0.5 * short)
    with pytest.raises(ValueError, match="move goal"):
        PlanTask()
