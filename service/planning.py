"""``plan`` in the service: wire requests → :class:`sqpd.models.planning.Planner` → answers.

Each request's scene comes from the core exactly as for ``predict`` (given objects, or
recognised from its point cloud, with the same refusals); the planner then rolls its candidates
out through the core's :class:`~sqpd.models.pipeline.GTPipeline` (one batched call per step).
Plans of one micro-batch run one after the other: each is already a batch of hundreds of
predictions. Metres, radians, quaternions (x, y, z, w), the request's frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch

from sqpd.client.plan_schema import (
    PlanCandidate,
    PlannedPush,
    PlanRequest,
    PlanResponse,
    PlanStep,
)
from sqpd.client.plan_schema import PlanTask as WireTask
from sqpd.client.schema import Push, SceneObject
from sqpd.models.deadline import Cancelled, Deadline
from sqpd.models.pipeline import overlapping_before
from sqpd.models.planning import MoveGoal, PlanBudget, PlannedSequence, Planner, PlanResult
from sqpd.models.planning import PlanTask as ModelTask
from sqpd.models.planning.candidates import START_OFFSETS
from sqpd.service.core import _NO_TIMING, ModelCore, ModelNotLoaded, _wire_poses
from sqpd.service.errors import invalid
from sqpd.service.table_height import TableChoice


def model_task(task: WireTask) -> ModelTask:
    """The planner's task for a wire task."""
    move = None
    if task.move is not None:
        m = task.move
        move = MoveGoal(m.target, m.goal, m.tolerance, m.yaw, m.yaw_tolerance)
    bounds = None
    if task.bounds is not None:
        b = task.bounds
        bounds = (b.x_min, b.y_min, b.x_max, b.y_max)
    return ModelTask(
        move=move,
        singulate=None if task.singulate is None else task.singulate.distance,
        move_weight=task.move_weight,
        singulate_weight=task.singulate_weight,
        bounds=bounds,
    )


def wire_task(task: ModelTask) -> WireTask:
    """The wire task of a planner's task (the inverse of :func:`model_task`)."""
    data: dict[str, Any] = {"move_weight": task.move_weight,
                            "singulate_weight": task.singulate_weight}  # fmt: skip
    if task.move is not None:
        m = task.move
        data["move"] = {"target": m.target, "goal": m.position, "tolerance": m.tolerance,
                        "yaw": m.yaw, "yaw_tolerance": m.yaw_tolerance}  # fmt: skip
    if task.singulate is not None:
        data["singulate"] = {"distance": task.singulate}
    if task.bounds is not None:
        data["bounds"] = dict(zip(("x_min", "y_min", "x_max", "y_max"), task.bounds, strict=True))
    return WireTask.model_validate(data)


def _candidate(rank: int, sequence: PlannedSequence, count: int) -> PlanCandidate:
    poses = _wire_poses(sequence.positions, sequence.quaternions, [count] * len(sequence.scores))
    starts, directions = sequence.starts.tolist(), sequence.directions.tolist()
    steps = [
        PlanStep(
            push=PlannedPush(
                push=Push(start=tuple(starts[k]), direction=tuple(directions[k])),
                object=int(sequence.target[k]),
                direction_index=int(sequence.direction[k]),
                level=int(sequence.level[k]),
                offset=START_OFFSETS[int(sequence.offset[k])],
            ),
            poses=poses[k],
            score=float(sequence.scores[k]),
        )
        for k in range(len(sequence.scores))
    ]
    return PlanCandidate(rank=rank, steps=steps, score=sequence.value, task_holds=sequence.holds)


def _response(
    result: PlanResult,
    objects: list[SceneObject],
    overlapping: bool,
    versions: dict[str, str],
    table: TableChoice,
) -> PlanResponse:
    return PlanResponse(
        objects=objects,
        candidates=[_candidate(r, s, len(objects)) for r, s in enumerate(result.sequences)],
        score_now=result.score_now,
        task_holds=result.holds_now,
        sampled=result.sampled,
        collided=result.collided,
        predictions=result.predictions,
        planning_ms={stage: 1e3 * s for stage, s in result.seconds.items()},
        overlapping_before=overlapping,
        models=versions,
        timing_ms=_NO_TIMING,
        table_z=table.table_z,
        warnings=list(table.warnings),
    )


def plan_requests(
    core: ModelCore, requests: Sequence[PlanRequest], deadline: Deadline | None = None
) -> list[PlanResponse | BaseException]:
    """One plan per request (the engine's ``plan`` handler; a missing model refuses all)."""
    # PlanRequest has the scene fields of PredictRequest (objects or point_cloud, table_z,
    # segmentation): the core builds its scene as for predict.
    try:
        scene, echo, _, ok, out, tables, _ = core._pending("plan", cast(Any, requests), deadline)
    except ModelNotLoaded as exc:
        return [exc] * len(requests)
    planner = Planner(core.gt)
    versions = core.versions
    overlapping = overlapping_before(scene, core.gt.measurement).tolist() if ok else []
    for k, i in enumerate(ok):
        request = requests[i]
        count = len(echo[k])
        move = request.task.move
        if move is not None and move.target >= count:
            out[i] = invalid(
                "task.move.target", "target_out_of_range",
                f"target {move.target} names no object: {count} were recognised",
            )  # fmt: skip
            continue
        one = scene.select(torch.tensor([k]))
        b = request.budget
        budget = PlanBudget(
            candidates=b.candidates, horizon=b.horizon, seed=b.seed,
            cem_iterations=b.cem_iterations, elite_fraction=b.elite_fraction, top=b.top,
            repulsion=request.repulsion,
        )  # fmt: skip
        table = tables[i]
        mine = None if deadline is None else deadline.select(torch.tensor([k]))
        try:
            result = planner.plan(one, table.table_z, model_task(request.task), budget, mine)
        except Cancelled as exc:
            out[i] = exc
            continue
        out[i] = _response(result, echo[k], bool(overlapping[k]), versions, table)
    return out
