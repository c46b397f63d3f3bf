"""The wire schema of ``plan`` (``POST /v1/plan``, Zenoh ``<prefix>/plan``): push planning.

A request gives a scene as every other operation does (``objects``, or ``point_cloud`` with
``table_z``), a task and a budget; the answer ranks the best candidate push sequences, each
with its pushes, the objects' predicted poses after every push and their task scores. The
robot executes the first push of the best candidate and asks again (receding horizon).

Units and frames as in :mod:`sqpd.client.schema`: metres, radians, quaternions (x, y, z, w),
the request's frame (normally the robot base). The planner's candidates follow the official
SQPD-Net sampler: 8 world directions k·π/4, pushes through an object's centre starting
ceil(100·min(a1, a2))/100 + 0.03 + {0, 0.02, 0.04, 0.06} m before it, at most two heights
kept 2 cm below the object's top, each push 0.10 m.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from sqpd.client.schema import (
    BatchSize,
    ModelVersions,
    Pose,
    Push,
    SceneObject,
    Timing,
    UsedTableZ,
    Warnings,
    WireModel,
    WorkspaceMetres,
    _context_cap,
    _SceneInput,
)

#: Most candidate sequences one plan may roll out, over all its rounds (a service sets a lower
#: cap with SQPD_MAX_PLAN_CANDIDATES).
MAX_PLAN_CANDIDATES = 20_000
#: Most pushes per candidate sequence (a service: SQPD_MAX_PLAN_HORIZON).
MAX_PLAN_HORIZON = 10
#: Most refinement rounds after the first.
MAX_CEM_ITERATIONS = 10
#: Most ranked candidates in an answer.
MAX_PLAN_TOP = 50

Positive = Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False)]
Weight = Annotated[float, Field(ge=0.0, le=1e3, allow_inf_nan=False)]


class MoveTask(WireModel):
    """Bring one object to a goal position (and optionally a goal yaw)."""

    target: int = Field(
        ge=0,
        description="index of the object to move: in the request's objects, or (point cloud) "
        "in the recognised objects, largest segment first",
    )
    goal: tuple[WorkspaceMetres, WorkspaceMetres] = Field(
        description="goal position of the object's centre x, y, metres"
    )
    tolerance: Positive = Field(default=0.02, description="success radius, metres")
    yaw: float | None = Field(
        default=None, ge=-2 * math.pi, le=2 * math.pi, allow_inf_nan=False,
        description="goal yaw of the object's x-axis, radians; null: any yaw",
    )  # fmt: skip
    yaw_tolerance: float = Field(
        default=0.2, gt=0.0, le=math.pi, allow_inf_nan=False, description="radians"
    )


class SingulateTask(WireModel):
    """Every pair of objects at least ``distance`` apart (planar centre distance)."""

    distance: Positive = Field(default=0.1, description="τ, metres")


class Workspace(WireModel):
    """Bounds every object's centre must stay within (x, y), metres."""

    x_min: WorkspaceMetres
    y_min: WorkspaceMetres
    x_max: WorkspaceMetres
    y_max: WorkspaceMetres

    @model_validator(mode="after")
    def _ordered(self) -> Any:
        if self.x_min >= self.x_max or self.y_min >= self.y_max:
            raise PydanticCustomError(
                "bounds_empty", "the workspace needs x_min < x_max and y_min < y_max"
            )
        return self


class PlanTask(WireModel):
    """What the pushes are for: ``move``, ``singulate`` or both (a weighted sum of their
    scores), within optional workspace ``bounds``."""

    move: MoveTask | None = None
    singulate: SingulateTask | None = None
    move_weight: Weight = 1.0
    singulate_weight: Weight = 1.0
    bounds: Workspace | None = None

    @model_validator(mode="after")
    def _something(self) -> Any:
        if self.move is None and self.singulate is None:
            raise PydanticCustomError("task_empty", "a task needs 'move', 'singulate' or both")
        return self


class PlanBudget(WireModel):
    """How much the planner may try."""

    candidates: int = Field(
        default=300, ge=1, le=MAX_PLAN_CANDIDATES,
        description="candidate push sequences per round; candidates × (1 + cem_iterations) "
        "at most the service's cap (SQPD_MAX_PLAN_CANDIDATES)",
    )  # fmt: skip
    horizon: int = Field(
        default=1, ge=1, le=MAX_PLAN_HORIZON,
        description="pushes per sequence (at most SQPD_MAX_PLAN_HORIZON)",
    )  # fmt: skip
    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="the same seed, the same plan")
    cem_iterations: int = Field(
        default=0, ge=0, le=MAX_CEM_ITERATIONS,
        description="cross-entropy refinement rounds after the random-shooting round",
    )  # fmt: skip
    elite_fraction: float = Field(default=0.1, gt=0.0, le=1.0, allow_inf_nan=False)
    top: int = Field(default=5, ge=1, le=MAX_PLAN_TOP, description="ranked candidates answered")


def _budget_errors(budget: PlanBudget, info: ValidationInfo) -> list[InitErrorDetails]:
    errors = []
    cap = _context_cap(info, "max_plan_candidates", MAX_PLAN_CANDIDATES + 1)
    total = budget.candidates * (1 + budget.cem_iterations)
    if total > cap:
        errors.append(InitErrorDetails(
            type=PydanticCustomError(
                "plan_budget", "candidates × (1 + cem_iterations) = {total} is over the cap "
                "of {cap}", {"total": total, "cap": cap},
            ),
            loc=("candidates",), input=budget.candidates,
        ))  # fmt: skip
    horizon_cap = _context_cap(info, "max_plan_horizon", MAX_PLAN_HORIZON + 1)
    if budget.horizon > horizon_cap:
        errors.append(InitErrorDetails(
            type=PydanticCustomError(
                "plan_horizon", "horizon {horizon} is over the cap of {cap}",
                {"horizon": budget.horizon, "cap": horizon_cap},
            ),
            loc=("horizon",), input=budget.horizon,
        ))  # fmt: skip
    return errors


class PlanRequest(_SceneInput):
    """``POST /v1/plan``: rank candidate push sequences for a task.

    Metres, radians, quaternions (x, y, z, w), request frame (normally the robot base).
    """

    task: PlanTask
    budget: PlanBudget = Field(default_factory=PlanBudget)
    repulsion: bool = Field(
        default=True, description="repulse every predicted step of every candidate"
    )

    @field_validator("budget")
    @classmethod
    def _budget_cap(cls, value: PlanBudget, info: ValidationInfo) -> PlanBudget:
        errors = _budget_errors(value, info)
        if errors:
            raise ValidationError.from_exception_data("budget", errors)
        return value

    @model_validator(mode="after")
    def _target_exists(self) -> Any:
        move = self.task.move
        if move is not None and self.objects is not None and move.target >= len(self.objects):
            raise ValidationError.from_exception_data("task", [InitErrorDetails(
                type=PydanticCustomError(
                    "target_out_of_range",
                    "task.move.target {target} names no object (the scene has {count})",
                    {"target": move.target, "count": len(self.objects)},
                ),
                loc=("task", "move", "target"), input=move.target,
            )])  # fmt: skip
        return self


class PlannedPush(WireModel):
    """One push of a candidate, and the sampler's choices that made it."""

    push: Push
    object: int = Field(ge=0, description="index of the object pushed")
    direction_index: int = Field(ge=0, le=7, description="k of the world direction k·π/4")
    level: int = Field(ge=0, description="height level: tip at table_z + 0.008 + level·0.048 m")
    offset: float = Field(ge=0.0, description="the start offset beyond the clearance, metres")


class PlanStep(WireModel):
    """One push of a candidate and the predicted outcome."""

    push: PlannedPush
    poses: list[Pose] = Field(description="every object's predicted pose after the push")
    score: float = Field(description="the task's score after the push (higher is better)")


class PlanCandidate(WireModel):
    """One ranked candidate sequence, cut at its first step that did not improve the score."""

    rank: int = Field(ge=0, description="0 for the best")
    steps: list[PlanStep] = Field(min_length=1)
    score: float = Field(description="the task's score after the last step")
    task_holds: bool = Field(description="the task holds after the last step (predicted)")


class PlanResponse(WireModel):
    """Answer of ``/v1/plan``: execute ``candidates[0].steps[0].push.push`` and plan again."""

    objects: list[SceneObject] = Field(description="the scene planned on (given or recognised)")
    candidates: list[PlanCandidate] = Field(
        description="best first; empty when every candidate's first push collided"
    )
    score_now: float = Field(description="the task's score of the scene as it is")
    task_holds: bool = Field(description="the task holds already")
    sampled: int = Field(ge=0, description="candidate sequences drawn, over all rounds")
    collided: int = Field(ge=0, description="those dropped: the pusher would hit an object")
    predictions: int = Field(ge=0, description="scene predictions run")
    planning_ms: dict[str, float] = Field(
        description="time per stage, ms: sample, collision, predict, score, total"
    )
    overlapping_before: bool = False
    models: ModelVersions
    timing_ms: Timing
    batch_size: BatchSize = 1
    table_z: UsedTableZ = None
    warnings: Warnings = Field(default_factory=list)
