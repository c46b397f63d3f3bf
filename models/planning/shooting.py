"""Random-shooting model-predictive push planning, with an optional cross-entropy refinement.

:meth:`Planner.plan` draws S candidate sequences of H pushes (:mod:`.candidates`), drops the
pushes whose pusher would hit an object (:mod:`.collision`) and rolls the others out through
:class:`~sqpd.models.pipeline.GTPipeline` — one batched ``predict`` call per step for all
sequences still going (those whose pushes so far are equal share one prediction: the
sampler's discrete choices repeat), with or without repulsion. A sequence is cut at its first
step that does not improve the task's score (:mod:`.tasks`), at a collision, or once the task
holds; its value is the score after its last step. With ``cem_iterations`` > 0 the choices of
the best ``elite_fraction`` are counted and the next round draws from those frequencies
(smoothed); the answer ranks the sequences of every round. A robot executes the best
sequence's first push and plans again (receding horizon).

Everything is drawn from one ``torch.Generator`` seeded with the budget's seed: the same scene,
task and budget give the same plan. Metres, radians, world frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from sqpd.models.deadline import Deadline, check
from sqpd.models.pipeline import GTPipeline
from sqpd.models.planning.candidates import (
    DIRECTIONS,
    MAX_LEVEL,
    START_OFFSETS,
    PushChoices,
    built_levels,
    push_starts,
    uniform_choices,
)
from sqpd.models.planning.collision import pusher_collides
from sqpd.models.planning.tasks import PlanTask
from sqpd.models.scene import SceneBatch

#: Share of a CEM round's distribution kept from the previous round.
CEM_SMOOTHING = 0.3


@dataclass(frozen=True)
class PlanBudget:
    """How much a plan may try.

    Attributes:
        candidates: sequences per round. horizon: pushes per sequence.
        seed: the generator's seed. cem_iterations: refinement rounds after the first.
        elite_fraction: share of a round's valid sequences that shape the next round.
        top: how many ranked sequences the answer keeps. repulsion: repulse every step.
    """

    candidates: int = 300
    horizon: int = 1
    seed: int = 0
    cem_iterations: int = 0
    elite_fraction: float = 0.1
    top: int = 5
    repulsion: bool = True

    def __post_init__(self) -> None:
        if self.candidates < 1 or self.horizon < 1 or self.top < 1 or self.cem_iterations < 0:
            raise ValueError("candidates, horizon and top must be >= 1, cem_iterations >= 0")
        if not 0.0 < self.elite_fraction <= 1.0:
            raise ValueError("elite_fraction must lie in (0, 1]")


@dataclass(frozen=True)
class PlannedSequence:
    """One ranked sequence of L pushes.

    Attributes:
        target, direction, offset: (L,) long, the choices of each push. level: (L,) long,
            the height level each push was built at (the drawn level, lowered where
            :func:`~sqpd.models.planning.candidates.allowed_levels` caps it).
        starts, directions: (L, 3) the pushes (tip start, unit direction), metres.
        positions: (L, N, 3) and quaternions: (L, N, 4) (x, y, z, w), the predicted poses
            after every push. scores: (L,) the task score after every push.
        holds: the task holds after the last push (as predicted).
    """

    target: Tensor
    direction: Tensor
    level: Tensor
    offset: Tensor
    starts: Tensor
    directions: Tensor
    positions: Tensor
    quaternions: Tensor
    scores: Tensor
    holds: bool

    @property
    def value(self) -> float:
        return float(self.scores[-1])


@dataclass(frozen=True)
class PlanResult:
    """A plan: the ranked sequences, the current state's score, and what it cost.

    Attributes:
        sequences: best first (at most ``top``; none when every candidate collided).
        score_now: the task's score of the scene as given. holds_now: the task holds already.
        sampled: sequences drawn over all rounds. collided: those whose first push collided.
        predictions: scene predictions run (sum over steps and rounds): sequences whose pushes
            so far are equal share one.
        seconds: time per stage ("sample", "collision", "predict", "score", "total").
    """

    sequences: list[PlannedSequence]
    score_now: float
    holds_now: bool
    sampled: int
    collided: int
    predictions: int
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class _Rollouts:
    """S sequences rolled out: their effective length L_s and every step's outcome."""

    choices: PushChoices
    length: Tensor  # (S,) long, 0 when the first push collided
    starts: Tensor  # (S, H, 3)
    directions: Tensor  # (S, H, 3)
    positions: Tensor  # (S, H, N, 3)
    quaternions: Tensor  # (S, H, N, 4)
    scores: Tensor  # (S, H)
    holds: Tensor  # (S,) bool after the last kept step

    def values(self) -> Tensor:
        """(S,) the score after each sequence's last kept push, −inf without one."""
        last = (self.length - 1).clamp(min=0)
        value = self.scores.gather(1, last[:, None])[:, 0]
        return torch.where(self.length > 0, value, torch.full_like(value, -math.inf))


class _Clock:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - since
        return now


class Planner:
    """Push planning over a :class:`GTPipeline` (which must hold a dynamics model)."""

    def __init__(self, pipeline: GTPipeline) -> None:
        if pipeline.dynamics is None:
            raise ValueError("planning needs a GTPipeline with a dynamics model")
        self.pipeline = pipeline

    def plan(
        self,
        scene: SceneBatch,
        table_z: float,
        task: PlanTask,
        budget: PlanBudget,
        deadline: Deadline | None = None,
    ) -> PlanResult:
        """Plan pushes for one scene.

        Args:
            scene: one scene (B = 1), world frame, upright objects.
            table_z: the table top's height, metres.
            task: what the pushes are for (its object slots index ``scene``).
            budget: candidates, horizon, seed, refinement.
            deadline: checked before every batched prediction (raises ``Cancelled``).
        """
        if scene.num_scenes != 1:
            raise ValueError(f"plan takes one scene, got {scene.num_scenes}")
        count = int(scene.counts[0])
        if count < 1:
            raise ValueError("the scene has no objects")
        clock = _Clock()
        began = time.perf_counter()
        generator = torch.Generator().manual_seed(budget.seed)
        now = task.score(scene.positions, scene.quaternions, scene.mask)
        holds_now = bool(task.holds(scene.positions, scene.quaternions, scene.mask)[0])
        rounds: list[_Rollouts] = []
        predictions = 0
        choices = uniform_choices(count, budget.candidates, budget.horizon, generator)
        for round_index in range(budget.cem_iterations + 1):
            if round_index > 0:
                t = time.perf_counter()
                choices = _refined_choices(rounds[-1], count, budget, generator)
                clock.add("sample", t)
            rolled, ran = self._rollout(
                scene, choices, table_z, task, budget.repulsion, clock, deadline
            )
            rounds.append(rolled)
            predictions += ran
        t = time.perf_counter()
        sequences = _ranked(rounds, budget.top, table_z)
        clock.add("score", t)
        clock.seconds["total"] = time.perf_counter() - began
        return PlanResult(
            sequences=sequences,
            score_now=float(now[0]),
            holds_now=holds_now,
            sampled=sum(int(r.length.shape[0]) for r in rounds),
            collided=sum(int((r.length == 0).sum()) for r in rounds),
            predictions=predictions,
            seconds=clock.seconds,
        )

    def _rollout(
        self,
        scene: SceneBatch,
        choices: PushChoices,
        table_z: float,
        task: PlanTask,
        repulsion: bool,
        clock: _Clock,
        deadline: Deadline | None,
    ) -> tuple[_Rollouts, int]:
        """Roll S sequences out from ``scene``, each step one pipeline call for the sequences
        still going; returns them and the number of scene predictions run."""
        s, h = choices.shape
        n, dtype = scene.max_objects, scene.dtype
        out = _Rollouts(
            choices, torch.zeros(s, dtype=torch.long), torch.zeros(s, h, 3, dtype=dtype),
            torch.zeros(s, h, 3, dtype=dtype), torch.zeros(s, h, n, 3, dtype=dtype),
            torch.zeros(s, h, n, 4, dtype=dtype), torch.full((s, h), -math.inf, dtype=dtype),
            torch.zeros(s, dtype=torch.bool),
        )  # fmt: skip
        active = torch.arange(s)
        pushes = torch.zeros(s, h, 6, dtype=dtype)  # each step's start and direction
        state = scene.select(torch.zeros(s, dtype=torch.long))
        previous = task.score(scene.positions, scene.quaternions, scene.mask).expand(s)
        ran = 0
        for k in range(h):
            t = time.perf_counter()
            start, unit = push_starts(
                state, choices.target[active, k], choices.direction[active, k],
                choices.level[active, k], choices.offset[active, k], table_z,
            )  # fmt: skip
            t = clock.add("sample", t)
            free = ~pusher_collides(state, start, unit)
            t = clock.add("collision", t)
            active, state, start, unit = active[free], state.select(free), start[free], unit[free]
            previous = previous[free]
            if len(active) == 0:
                break
            pushes[active, k] = torch.cat([start, unit], -1)
            # Sequences whose pushes so far are equal are in equal states: predict each once.
            key = pushes[active, : k + 1].reshape(len(active), -1)
            _, inverse = torch.unique(key, dim=0, return_inverse=True)
            first = torch.full((int(inverse.max()) + 1,), len(active)).scatter_reduce(
                0, inverse, torch.arange(len(active)), "amin"
            )
            check(deadline, f"plan step {k + 1} of {h}")
            step = self.pipeline.predict(
                state.select(first), start[first], unit[first], table_z, use_repulsion=repulsion
            )
            ran += len(first)
            t = clock.add("predict", t)
            after = step.final.select(inverse)
            score = task.score(after.positions, after.quaternions, after.mask)
            holds = task.holds(after.positions, after.quaternions, after.mask)
            kept = (score > previous) if k > 0 else torch.ones_like(holds)
            rows = active[kept]
            out.length[rows] = k + 1
            out.starts[rows, k], out.directions[rows, k] = start[kept], unit[kept]
            out.positions[rows, k] = after.positions[kept]
            out.quaternions[rows, k] = after.quaternions[kept]
            out.scores[rows, k] = score[kept]
            out.holds[rows] = holds[kept]
            going = (score > previous) & ~holds
            active, state, previous = active[going], after.select(going), score[going]
            clock.add("score", t)
            if len(active) == 0:
                break
        return out, ran


def _refined_choices(
    last: _Rollouts, count: int, budget: PlanBudget, generator: torch.Generator
) -> PushChoices:
    """The next CEM round's choices: drawn from the smoothed frequencies of the elite
    sequences' kept pushes (uniform where no elite push was counted)."""
    values = last.values()
    valid = int((last.length > 0).sum())
    if valid == 0:
        return uniform_choices(count, budget.candidates, budget.horizon, generator)
    elite_count = max(1, math.ceil(budget.elite_fraction * valid))
    elite = torch.sort(values, descending=True, stable=True).indices[:elite_count]
    chosen = last.choices.select(elite)
    steps = torch.arange(budget.horizon)[None, :] < last.length[elite][:, None]  # (E, H)
    drawn = []
    variables = ((chosen.target, count), (chosen.direction, DIRECTIONS),
                 (chosen.level, MAX_LEVEL + 1), (chosen.offset, len(START_OFFSETS)))  # fmt: skip
    for values_of, classes in variables:
        counts = torch.zeros(budget.horizon, classes, dtype=torch.float64)
        rows = torch.arange(budget.horizon)[None, :].expand_as(values_of)
        counts.index_put_((rows[steps], values_of[steps]), torch.ones(int(steps.sum())).double(),
                          accumulate=True)  # fmt: skip
        total = counts.sum(-1, keepdim=True)
        frequency = torch.where(total > 0, counts / total.clamp(min=1), 1.0 / classes)
        probability = (1 - CEM_SMOOTHING) * frequency + CEM_SMOOTHING / classes
        sample = torch.multinomial(probability, budget.candidates, replacement=True,
                                   generator=generator)  # fmt: skip
        drawn.append(sample.T.contiguous())
    return PushChoices(*drawn)


def _ranked(rounds: list[_Rollouts], top: int, table_z: float) -> list[PlannedSequence]:
    """The ``top`` best sequences of all rounds with distinct pushes, best first (ties: the
    earlier first)."""
    values = torch.cat([r.values() for r in rounds])
    owner = torch.cat([torch.full((len(r.length),), i) for i, r in enumerate(rounds)])
    local = torch.cat([torch.arange(len(r.length)) for r in rounds])
    order = torch.sort(values, descending=True, stable=True).indices
    out: list[PlannedSequence] = []
    seen: set[tuple[int, ...]] = set()
    for index in order.tolist():
        if len(out) == top or not math.isfinite(float(values[index])):
            break
        r, i = rounds[int(owner[index])], int(local[index])
        length = int(r.length[i])
        c = r.choices
        key = tuple(torch.cat([r.starts[i, :length], r.directions[i, :length]]).flatten().tolist())
        if key in seen:
            continue
        seen.add(key)
        out.append(
            PlannedSequence(
                c.target[i, :length],
                c.direction[i, :length],
                built_levels(r.starts[i, :length], table_z),
                c.offset[i, :length],
                r.starts[i, :length],
                r.directions[i, :length],
                r.positions[i, :length],
                r.quaternions[i, :length],
                r.scores[i, :length],
                bool(r.holds[i]),
            )
        )
    return out


def random_push(
    scene: SceneBatch, table_z: float, generator: torch.Generator, attempts: int = 50
) -> tuple[Tensor, Tensor] | None:
    """A uniformly drawn collision-free push for one scene ((3,) start, (3,) direction), or
    None when ``attempts`` draws all collide: the "random pushes" baseline."""
    count = int(scene.counts[0])
    choices = uniform_choices(count, attempts, 1, generator)
    state = scene.select(torch.zeros(attempts, dtype=torch.long))
    start, unit = push_starts(
        state, choices.target[:, 0], choices.direction[:, 0], choices.level[:, 0],
        choices.offset[:, 0], table_z,
    )  # fmt: skip
    free = (~pusher_collides(state, start, unit)).nonzero().flatten()
    if len(free) == 0:
        return None
    first = int(free[0])
    return start[first], unit[first]
