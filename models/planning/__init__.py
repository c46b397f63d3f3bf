"""Push planning on the learned dynamics (no HTTP, no Zenoh): candidate pushes as the official
SQPD-Net sampler draws them, the pusher's collision check, task scores, and random shooting
with an optional cross-entropy refinement (:class:`Planner`)."""

from sqpd.models.planning.shooting import (
    PlanBudget,
    PlannedSequence,
    Planner,
    PlanResult,
    random_push,
)
from sqpd.models.planning.tasks import MoveGoal, PlanTask

__all__ = [
    "MoveGoal",
    "PlanBudget",
    "PlanResult",
    "PlanTask",
    "PlannedSequence",
    "Planner",
    "random_push",
]
