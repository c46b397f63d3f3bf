"""``plan`` against a real service on the bundled models: HTTP (uvicorn on 127.0.0.1) and Zenoh
(a peer on loopback), both tasks, seeded reproducibility, the answer against the planner run
in this process on the same checkpoint, and bad tasks and budgets refused with 422 naming the
field, the budget bounded by the service's settings."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import pytest
import torch

from sqpd.client.http import SqpdClient, SqpdError
from sqpd.client.plan_schema import PlanRequest, PlanResponse
from sqpd.client.schema import SceneObject
from sqpd.client.zenoh_client import ZenohClient
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.pipeline import GTPipeline
from sqpd.models.planning import Planner
from sqpd.service.core import wire_scene
from sqpd.service.loading import find_models
from sqpd.service.planning import model_task
from sqpd.service.settings import Settings
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.helpers import ServiceProcess, free_port, post

pytestmark = pytest.mark.skipif(
    not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled dynamics checkpoint"
)
TABLE = 0.243
MAX_CANDIDATES, MAX_HORIZON = 400, 3


@dataclass
class Planning:
    process: ServiceProcess
    zenoh: str


@pytest.fixture(scope="module")
def planning() -> Iterator[Planning]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = ServiceProcess(
        Settings(
            port=free_port(), zenoh_listen=[endpoint], table_z=TABLE,
            max_plan_candidates=MAX_CANDIDATES, max_plan_horizon=MAX_HORIZON,
        )
    ).start()  # fmt: skip
    try:
        yield Planning(process.wait(), endpoint)
    finally:
        process.stop()


def _box(x: float, y: float, half: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "shape": {"size": list(half), "exponents": [0.2, 0.2]},
        "pose": {"position": [x, y, TABLE + half[2]], "orientation": [0.0, 0.0, 0.0, 1.0]},
    }


#: Three boxes 1 cm apart in a row, and a cylinder off to the side.
OBJECTS = [
    _box(0.35, 0.0, (0.025, 0.03, 0.03)),
    _box(0.41, 0.0, (0.025, 0.03, 0.04)),
    _box(0.47, 0.0, (0.025, 0.03, 0.03)),
    {
        "shape": {"size": [0.03, 0.03, 0.05], "exponents": [0.2, 1.0]},
        "pose": {"position": [0.42, 0.15, TABLE + 0.05], "orientation": [0.0, 0.0, 0.0, 1.0]},
    },
]
SINGULATE = {"singulate": {"distance": 0.09}}
MOVE = {"move": {"target": 1, "goal": [0.41, 0.09], "tolerance": 0.02}}


def _check_answer(answer: PlanResponse, count: int) -> None:
    assert answer.candidates, "every candidate collided"
    scores = [c.score for c in answer.candidates]
    assert scores == sorted(scores, reverse=True)
    assert [c.rank for c in answer.candidates] == list(range(len(scores)))
    assert scores[0] > answer.score_now  # the best candidate improves the task
    for candidate in answer.candidates:
        assert all(len(step.poses) == count for step in candidate.steps)
        assert candidate.steps[-1].score == candidate.score
        for step in candidate.steps:  # the level the push was built at, as documented
            tip = step.push.push.start[2]
            assert tip == pytest.approx(TABLE + 0.008 + 0.048 * step.push.level, abs=1e-5)
    assert answer.sampled >= answer.collided
    assert answer.predictions >= 1
    assert {"sample", "collision", "predict", "score", "total"} <= set(answer.planning_ms)
    assert answer.timing_ms.compute > 0


def test_both_tasks_over_http_and_the_seeded_plan_is_reproducible(planning: Planning) -> None:
    budget = {"candidates": 120, "horizon": 2, "seed": 5}
    with SqpdClient(planning.process.url, timeout=120) as client:
        singulate = client.plan(objects=OBJECTS, task=SINGULATE, budget=budget)
        move = client.plan(objects=OBJECTS, task=MOVE, budget=budget, repulsion=False)
        again = client.plan(objects=OBJECTS, task=SINGULATE, budget=budget)
        other = client.plan(objects=OBJECTS, task=SINGULATE, budget={**budget, "seed": 6})
    _check_answer(singulate, len(OBJECTS))
    _check_answer(move, len(OBJECTS))
    assert singulate.score_now < 0
    assert not singulate.task_holds
    assert again.candidates == singulate.candidates
    assert again.sampled == singulate.sampled
    assert other.candidates != singulate.candidates
    # the moved object's predicted centre ends nearer the goal than it starts
    best = move.candidates[0].steps[-1].poses[1].position
    assert abs(best[1] - 0.09) < 0.09


def test_the_answer_is_the_planner_on_the_same_checkpoint(planning: Planning) -> None:
    request = PlanRequest.model_validate(
        {"objects": OBJECTS, "task": SINGULATE, "budget": {"candidates": 60, "seed": 2}}
    )
    with SqpdClient(planning.process.url, timeout=120) as client:
        answer = client.plan(request)
    torch.set_num_threads(1)
    found = find_models(BUNDLED_WEIGHTS, Settings().repulsion)
    planner = Planner(GTPipeline(load_dynamics(BUNDLED_WEIGHTS / "dynamics"), found.repulsion))
    from sqpd.models.planning import PlanBudget

    scene = wire_scene([[SceneObject.model_validate(o) for o in OBJECTS]])
    direct = planner.plan(scene, TABLE, model_task(request.task), PlanBudget(60, seed=2))
    assert len(direct.sequences) == len(answer.candidates)
    for sequence, candidate in zip(direct.sequences, answer.candidates, strict=True):
        assert [s.push.object for s in candidate.steps] == sequence.target.tolist()
        assert [s.push.direction_index for s in candidate.steps] == sequence.direction.tolist()
        assert candidate.score == pytest.approx(sequence.value, abs=1e-5)


def test_both_tasks_over_zenoh_match_http(planning: Planning) -> None:
    budget = {"candidates": 80, "horizon": 1, "seed": 9}
    with ZenohClient([planning.zenoh], timeout=120) as client:
        singulate = client.plan(objects=OBJECTS, task=SINGULATE, budget=budget)
        move = client.plan(objects=OBJECTS, task=MOVE, budget=budget)
    _check_answer(singulate, len(OBJECTS))
    _check_answer(move, len(OBJECTS))
    with SqpdClient(planning.process.url, timeout=120) as client:
        over_http = client.plan(objects=OBJECTS, task=MOVE, budget=budget)
    assert over_http.candidates == move.candidates


BAD = [
    ({"task": {}}, "task", "task_empty"),
    ({"task": {"move": {"target": 4, "goal": [0.4, 0.0]}}}, "task.move.target",
     "target_out_of_range"),
    ({"task": {"move": {"target": 0, "goal": [0.4, 0.0], "tolerance": -0.01}}},
     "task.move.tolerance", "greater_than"),
    ({"task": {"singulate": {"distance": 0.1}, "bounds": {"x_min": 0.5, "y_min": -0.2,
                                                          "x_max": 0.3, "y_max": 0.2}}},
     "task.bounds", "bounds_empty"),
    ({"task": SINGULATE, "budget": {"candidates": MAX_CANDIDATES + 1}}, "budget.candidates",
     "plan_budget"),
    ({"task": SINGULATE, "budget": {"candidates": 201, "cem_iterations": 1}},
     "budget.candidates", "plan_budget"),
    ({"task": SINGULATE, "budget": {"horizon": MAX_HORIZON + 1}}, "budget.horizon",
     "plan_horizon"),
    ({"task": SINGULATE, "budget": {"candidates": 0}}, "budget.candidates",
     "greater_than_equal"),
    ({"task": SINGULATE, "budget": {"seed": -1}}, "budget.seed", "greater_than_equal"),
    ({"task": "singulate"}, "task", "model_type"),
]  # fmt: skip


@pytest.mark.parametrize(("fields", "field", "rule"), BAD)
def test_bad_tasks_and_budgets_get_422_naming_the_field(
    planning: Planning, fields: dict[str, Any], field: str, rule: str
) -> None:
    with httpx.Client(timeout=60) as http:
        status, body = post(http, f"{planning.process.url}/v1/plan", {"objects": OBJECTS, **fields})
    assert status == 422, body
    details = body["error"]["details"]
    assert (field, rule) in [(d["field"], d["rule"]) for d in details], details


def test_bad_budget_over_zenoh_is_an_error_reply_naming_the_field(planning: Planning) -> None:
    with (
        ZenohClient([planning.zenoh], timeout=60, validate=False) as client,
        pytest.raises(SqpdError) as refused,
    ):
        client.plan(objects=OBJECTS, task=SINGULATE, budget={"horizon": MAX_HORIZON + 1})
    assert refused.value.status == 422
    assert [(d.field, d.rule) for d in refused.value.details] == [("budget.horizon",
                                                                   "plan_horizon")]  # fmt: skip


def _cloud(seed: int) -> np.ndarray:
    """Points on the tops and sides of two boxes 12 cm apart on the table (metres)."""
    rng = np.random.default_rng(seed)
    boxes = []
    for centre in ((0.38, 0.0), (0.50, 0.02)):
        points = rng.uniform(-1, 1, size=(600, 3)) * np.array([0.03, 0.03, 0.04])
        points[:300, 2] = 0.04  # the top face
        points[:, :2] += centre
        points[:, 2] += TABLE + 0.04
        boxes.append(points)
    return np.concatenate(boxes).astype(np.float32)


def test_a_plan_from_a_point_cloud_and_its_target_checked_after_recognition(
    planning: Planning,
) -> None:
    cloud = _cloud(1)
    with SqpdClient(planning.process.url, timeout=120) as client:
        answer = client.plan(point_cloud=cloud, table_z=TABLE,
                             task={"singulate": {"distance": 0.2}},
                             budget={"candidates": 60, "seed": 1})  # fmt: skip
        with pytest.raises(SqpdError) as refused:
            client.plan(point_cloud=cloud, table_z=TABLE,
                        task={"move": {"target": 9, "goal": [0.4, 0.1]}},
                        budget={"candidates": 10})  # fmt: skip
    assert len(answer.objects) >= 2  # recognised from the cloud
    _check_answer(answer, len(answer.objects))
    assert refused.value.status == 422
    assert [(d.field, d.rule) for d in refused.value.details] == [
        ("task.move.target", "target_out_of_range")
    ]


def test_the_async_client_plans_the_same(planning: Planning) -> None:
    import asyncio

    from sqpd.client.http import AsyncSqpdClient

    budget = {"candidates": 40, "seed": 3}

    async def ask() -> PlanResponse:
        async with AsyncSqpdClient(planning.process.url, timeout=120) as client:
            return await client.plan(objects=OBJECTS, task=MOVE, budget=budget)

    answer = asyncio.run(ask())
    with SqpdClient(planning.process.url, timeout=120) as client:
        assert client.plan(objects=OBJECTS, task=MOVE, budget=budget).candidates == (
            answer.candidates
        )
