"""Stopping started work at its deadline (:mod:`sqpd.models.deadline`): the compiled repulsion
loops read the stop flag between iterations (set from another thread while they run), the torch
loop checks the deadline every iteration, and a rollout drops the scenes past their deadline
before their next push; nothing partial comes back."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import torch
from torch import Tensor

from sqpd.models.deadline import Cancelled, Deadline
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.repulsion_kernel import repulse_upright
from sqpd.models.scene import SceneBatch
from tests.helpers import boxes

pytestmark = pytest.mark.timeout(120)

SLACK_S = 2.0  # a loaded machine; one iteration of the 16-cube pile takes up to ~0.9 s here


def _pile(count: int, half: float) -> SceneBatch:
    """``count`` cubes of half-length ``half`` piled into each other, 1 mm apart (float64)."""
    return boxes([[half] * 3] * count, [[0.001 * i, 0.0] for i in range(count)], [0.0] * count)


class StillDynamics:
    """A test double of the dynamics: every object stays where it is."""

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        return scene.positions, scene.quaternions


def test_the_compiled_voxel_loop_stops_once_its_flag_is_set_from_another_thread() -> None:
    # Uncut: all 50 iterations, ~18 s on the 2-core test machine (~0.4-0.9 s per iteration).
    scene = _pile(16, 0.07)
    config = RepulsionConfig()
    tolerance = torch.full((1,), config.coarse_tolerance, dtype=torch.float64)
    repulse_upright(_pile(2, 0.03), config, config.balance, tolerance)  # compiled before timing
    flag = np.zeros(1, dtype=np.bool_)
    timer = threading.Timer(1.0, flag.__setitem__, (0, True))
    start = time.perf_counter()
    timer.start()
    partial = repulse_upright(scene, config, config.balance, tolerance, stop=flag)
    elapsed = time.perf_counter() - start
    assert partial is not None
    assert 1.0 <= elapsed < 1.0 + SLACK_S
    assert not bool(partial.converged[0])
    assert int(partial.iterations[0]) < config.max_iterations


def test_repulse_raises_cancelled_at_the_deadline_and_runs_fully_without_one() -> None:
    scene = _pile(16, 0.07)
    repulse(_pile(2, 0.03))  # compiled before timing
    deadline = Deadline.of([time.perf_counter() + 1.0])
    timer = threading.Timer(1.0, deadline.stop)
    start = time.perf_counter()
    timer.start()
    with pytest.raises(Cancelled, match="stopped at its deadline before"):
        repulse(scene, deadline=deadline)
    assert time.perf_counter() - start < 1.0 + SLACK_S
    small = _pile(2, 0.03)
    far = Deadline.of([time.perf_counter() + 60])
    assert bool(repulse(small, deadline=far).converged[0])  # a deadline not reached: no effect


def test_the_torch_loop_of_tilted_objects_checks_the_deadline() -> None:
    scene = _pile(3, 0.03)
    tilt = math.radians(10)
    quaternions = torch.tensor([[math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2)]] * 3)
    tilted = scene.with_poses(scene.positions, quaternions[None].to(torch.float64))
    assert repulse_upright(tilted, RepulsionConfig(), 0.0, torch.zeros(1)) is None  # torch path
    with pytest.raises(Cancelled, match="iteration 0 of the repulsion"):
        repulse(tilted, deadline=Deadline.of([time.perf_counter() - 1.0]))


def test_a_rollout_drops_the_scenes_past_their_deadline_before_their_next_push() -> None:
    scene = SceneBatch.cat([_pile(2, 0.03), _pile(2, 0.03)])
    pipeline = GTPipeline(StillDynamics())
    pushes = [torch.tensor([[-0.2, 0.0, 0.03]] * 2)] * 3
    directions = [torch.tensor([[1.0, 0.0, 0.0]] * 2)] * 3
    now = time.perf_counter()
    steps = pipeline.rollout(
        scene, pushes, directions, 0.0, deadline=Deadline.of([now - 1.0, now + 60])
    )
    assert [step.scenes.tolist() for step in steps] == [[1], [1], [1]]
    stopped = Deadline.of([now + 60, now + 60])
    stopped.stop()
    assert pipeline.rollout(scene, pushes, directions, 0.0, deadline=stopped) == []
    with pytest.raises(Cancelled, match="before the dynamics"):
        pipeline.predict(scene, pushes[0], directions[0], 0.0, deadline=stopped)
    whole = pipeline.rollout(scene, pushes, directions, 0.0, deadline=Deadline.of([now + 60] * 2))
    assert [step.scenes.tolist() for step in whole] == [[0, 1]] * 3


def test_a_deadline_selects_its_scenes_and_shares_its_flag() -> None:
    now = time.perf_counter()
    deadline = Deadline.of([now - 1.0, None, now + 60])
    assert deadline.alive().tolist() == [False, True, True]
    assert deadline.latest == math.inf
    part = deadline.select(torch.tensor([0]))
    assert part.stopped()
    rest = deadline.select(torch.tensor([1, 2]))
    assert not rest.stopped()
    deadline.stop()
    assert rest.stopped()
    assert rest.alive().tolist() == [False, False]
