"""Closed-loop push planning in MuJoCo: ``sqpd eval --sections plan``.

Each episode is a seeded scene of 2–6 upright objects in the MuJoCo pushing world
(:mod:`sqpd.client.sim`) and a task drawn for it:

- ``singulate``: a packed placement (objects 0–1 cm apart) and τ = :data:`SINGULATE_DISTANCE`
  between every pair of centres;
- ``move``: a random placement, a random object and a goal :data:`MOVE_DISTANCE` away from it
  in a random direction (inside the workspace), within :data:`MOVE_TOLERANCE`.

Both keep every object's centre inside the table's workspace. A scene whose task holds from the
start is drawn again. Then, at most :data:`MAX_PUSHES` times: the scene is perceived (the
simulated objects' true shapes and poses: the GT path), the task is checked on the simulated
state (success ends the episode), a policy chooses one push, and MuJoCo executes it. Policies:
the planner (:class:`~sqpd.models.planning.Planner`, random shooting, one step) on our network
with and without repulsion, on the imported official network when given, and uniformly random
collision-free pushes. The R-path rows see the scene as a robot does (:func:`camera_view`):
the camera's cloud, segmented and recognised, from the second push on against the last push's
prediction (the prior of a closed loop, identities kept). Every policy sees the same scenes and
tasks (the episode seed). Units: metres, radians, world frame.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sqpd.client.sim.objects import MaterialRanges, ObjectSpec, sample_object
from sqpd.client.sim.push import execute_push
from sqpd.client.sim.task import PlacementConfig, PushAction, sample_placement, yaw_quaternion
from sqpd.client.sim.world import (
    TABLE_TOP,
    WORKSPACE_MAX,
    WORKSPACE_MIN,
    Physics,
    PhysicsParams,
)
from sqpd.models.pipeline import RPipeline
from sqpd.models.planning import MoveGoal, PlanBudget, Planner, PlanTask, random_push
from sqpd.models.poses import yaw_from_quaternion
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch, SceneObjects

TASKS = ("singulate", "move")
MAX_PUSHES = 10
SINGULATE_DISTANCE = 0.10
MOVE_DISTANCE = (0.06, 0.12)
MOVE_TOLERANCE = 0.03
#: How much stricter the R path plans than the task it is scored on, metres (:func:`stricter`).
#: The camera's recognised centres err by up to ~1.5 cm: planned on the task itself, the R path
#: saw a singulation hold that was 0.4 mm short and pushed aimlessly until out of pushes.
PERCEPTION_MARGIN = 0.01
#: How far inside the workspace's edges the goals and the bounds lie, metres.
BOUNDS_MARGIN = 0.03
PUSH_SPEED = 0.075
BOUNDS = (
    WORKSPACE_MIN[0] + BOUNDS_MARGIN, WORKSPACE_MIN[1] + BOUNDS_MARGIN,
    WORKSPACE_MAX[0] - BOUNDS_MARGIN, WORKSPACE_MAX[1] - BOUNDS_MARGIN,
)  # fmt: skip


@dataclass(frozen=True)
class Decision:
    """One push a policy chose: tip ``start`` (3,) metres, unit ``direction`` (3,), and the
    scene it saw at the poses its plan predicts after the push (None: no prediction)."""

    start: Tensor
    direction: Tensor
    predicted: SceneBatch | None = None


@dataclass(frozen=True)
class LastStep:
    """What a closed loop keeps from its last decision: the task on the objects it saw (their
    slots) and the scene its chosen push was predicted to leave (the same slots)."""

    task: PlanTask
    predicted: SceneBatch


#: A policy: (scene, table_z, task, seed) → the push it chose, or None.
Policy = Callable[[SceneBatch, float, PlanTask, int], Decision | None]
#: What a policy sees: (physics, the true scene, the task, seed, the last step of this episode
#: or None before the first push) → the scene as perceived and the task on its objects, or None
#: when nothing was perceived. A view of None: the true scene (GT path).
View = Callable[
    [Physics, SceneBatch, PlanTask, int, LastStep | None], tuple[SceneBatch, PlanTask] | None
]


@dataclass
class Episode:
    """One scene and its task, ready to be played by any policy."""

    seed: int
    objects: list[ObjectSpec]
    positions: np.ndarray
    quaternions: np.ndarray
    task: PlanTask


@dataclass
class Outcome:
    """How one policy did on one episode."""

    success: bool
    pushes: int
    decision_seconds: list[float] = field(default_factory=list)


def perceive(objects: Sequence[ObjectSpec], physics: Physics) -> SceneBatch:
    """The simulated objects as one float32 scene: true shapes and positions, upright (the yaw
    of each orientation only, as the R path stands objects up; a settled object's few
    milli-radians of tilt would send repulsion to its slower path for tilted objects)."""
    positions, quaternions = physics.poses()
    sizes = np.stack([o.sq_size for o in objects])
    exponents = np.stack([o.sq_exponents for o in objects])
    yaw = yaw_from_quaternion(torch.as_tensor(quaternions, dtype=torch.float64))
    upright = yaw_quaternion(yaw.numpy())
    size, exponent, position, quaternion = (
        torch.as_tensor(a, dtype=torch.float32) for a in (sizes, exponents, positions, upright)
    )
    return SceneBatch.from_list([SceneObjects(size, exponent, position, quaternion)])


def draw_episode(task: str, count: int, seed: int) -> Episode:
    """A seeded scene of ``count`` objects and a ``task`` that does not hold yet."""
    rng = np.random.default_rng(seed)
    packed = PlacementConfig(contact_gap=(0.0, 0.01)) if task == "singulate" else PlacementConfig()
    for _ in range(200):
        objects = [sample_object(rng, "known", MaterialRanges()) for _ in range(count)]
        try:
            positions, yaws = sample_placement(objects, rng, packed)
        except RuntimeError:
            continue
        physics = Physics.build(objects, PhysicsParams())
        physics.set_poses(positions, yaw_quaternion(yaws))
        physics.settle()
        p, q = physics.poses()
        if np.any(np.abs(p[:, 2] - positions[:, 2]) > 0.002):
            continue
        plan_task = _draw_task(task, p, rng)
        if plan_task is None:
            continue
        scene = perceive(objects, physics)
        if not bool(plan_task.holds(scene.positions, scene.quaternions, scene.mask)[0]):
            return Episode(seed, objects, p, q, plan_task)
    raise RuntimeError(f"no {task} episode of {count} objects found for seed {seed}")


def _draw_task(task: str, positions: np.ndarray, rng: np.random.Generator) -> PlanTask | None:
    if task == "singulate":
        return PlanTask(singulate=SINGULATE_DISTANCE, bounds=BOUNDS)
    target = int(rng.integers(len(positions)))
    angle = float(rng.uniform(0.0, 2 * math.pi))
    distance = float(rng.uniform(*MOVE_DISTANCE))
    goal = positions[target, :2] + distance * np.array([math.cos(angle), math.sin(angle)])
    if not (BOUNDS[0] <= goal[0] <= BOUNDS[2] and BOUNDS[1] <= goal[1] <= BOUNDS[3]):
        return None
    move = MoveGoal(target, (float(goal[0]), float(goal[1])), tolerance=MOVE_TOLERANCE)
    return PlanTask(move=move, bounds=BOUNDS)


def play(
    episode: Episode, policy: Policy, max_pushes: int = MAX_PUSHES, view: View | None = None
) -> Outcome:
    """Run ``policy`` on ``episode`` in MuJoCo until the task holds or ``max_pushes`` pushes;
    it sees the scene through ``view`` (the true objects when None); the task is checked on
    the true objects."""
    physics = Physics.build(episode.objects, PhysicsParams())
    physics.set_poses(episode.positions, episode.quaternions)
    outcome = Outcome(False, 0)
    last: LastStep | None = None
    for step in range(max_pushes + 1):
        scene = perceive(episode.objects, physics)
        if bool(episode.task.holds(scene.positions, scene.quaternions, scene.mask)[0]):
            outcome.success = True
            return outcome
        if step == max_pushes or bool((scene.positions[0, :, 2] < TABLE_TOP).any()):
            return outcome  # out of pushes, or an object fell off the table
        began = time.perf_counter()
        seed = episode.seed * 1000 + step
        seen = (
            (scene, episode.task) if view is None
            else view(physics, scene, episode.task, seed, last)
        )  # fmt: skip
        push = None if seen is None else policy(seen[0], TABLE_TOP, seen[1], seed)
        outcome.decision_seconds.append(time.perf_counter() - began)
        if seen is None or push is None:
            return outcome
        last = None if push.predicted is None else LastStep(seen[1], push.predicted)
        start, direction = (t.double().numpy() for t in (push.start, push.direction))
        k = round(math.atan2(direction[1], direction[0]) / (math.pi / 4)) % 8
        execute_push(physics, PushAction(-1, k, 0.0, start, 0.10, PUSH_SPEED))
        physics.settle()
        outcome.pushes += 1
    return outcome


def planner_policy(planner: Planner, budget: PlanBudget) -> Policy:
    """The best first push of a plan and its predicted outcome (None when every candidate
    collided)."""

    def choose(scene: SceneBatch, table_z: float, task: PlanTask, seed: int) -> Decision | None:
        plan = planner.plan(scene, table_z, task, PlanBudget(
            candidates=budget.candidates, horizon=budget.horizon, seed=seed,
            repulsion=budget.repulsion, cem_iterations=budget.cem_iterations, top=1,
        ))  # fmt: skip
        if not plan.sequences:
            return None
        best = plan.sequences[0]
        predicted = scene.with_poses(best.positions[:1], best.quaternions[:1])
        return Decision(best.starts[0], best.directions[0], predicted)

    return choose


def stricter(task: PlanTask, margin: float) -> PlanTask:
    """``task`` made stricter by ``margin`` metres: singulation τ + margin, a move's tolerance
    less ``margin`` (at least half the tolerance)."""
    move = task.move
    if move is not None:
        move = replace(move, tolerance=max(move.tolerance - margin, move.tolerance / 2))
    singulate = None if task.singulate is None else task.singulate + margin
    return replace(task, move=move, singulate=singulate)


def camera_view(
    recogniser: RPipeline, prior: bool = True, margin: float = PERCEPTION_MARGIN
) -> View:
    """The R path: the official camera's cloud of the simulated scene (2048 points, the
    dataset's noise and table removal), recognised by ``recogniser`` (its segmenter); the
    task it plans on is the true one made stricter by ``margin`` (:func:`stricter`).

    With ``prior``, from the second push on the cloud is recognised against the last push's
    prediction (:meth:`~sqpd.models.pipeline.RPipeline.recognize_with_prior`), as a robot's
    closed loop does, and a ``move`` target is the object that continues the last one; else,
    and when no object continues it, the target is the recognised object whose centre is
    nearest the true target's (how the goal is given at the start)."""
    from sqpd.client.sim.camera import CloudConfig, RayCamera, official_camera, resample

    camera = RayCamera([official_camera()], CloudConfig())

    def see(
        physics: Physics, truth: SceneBatch, task: PlanTask, seed: int, last: LastStep | None
    ) -> tuple[SceneBatch, PlanTask] | None:
        rng = np.random.default_rng(seed)
        points, labels = camera.scan(physics.camera_view(), rng)
        if len(points) == 0:
            return None
        cloud, _ = resample(points, labels, CloudConfig().n_points, rng)
        clouds = torch.as_tensor(cloud, dtype=torch.float32)[None]
        identities: Tensor | None = None
        if prior and last is not None:
            recognised, identities = recogniser.recognize_with_prior(
                clouds, TABLE_TOP, last.predicted
            )
        else:
            recognised = recogniser.recognize(clouds, TABLE_TOP)
        scene = recognised.to(torch.float32)
        if not bool(scene.mask.any()):
            return None
        if task.move is None:
            return scene, stricter(task, margin)
        target = None
        if identities is not None and last is not None and last.task.move is not None:
            continuing = (identities[0] == last.task.move.target).nonzero().flatten()
            target = int(continuing[0]) if len(continuing) else None
        if target is None:
            true_xy = truth.positions[0, task.move.target, :2]
            gaps = (scene.positions[0, :, :2] - true_xy).norm(dim=-1)
            target = int(gaps.masked_fill(~scene.mask[0], math.inf).argmin())
        return scene, stricter(replace(task, move=replace(task.move, target=target)), margin)

    return see


def random_policy(scene: SceneBatch, table_z: float, task: PlanTask, seed: int) -> Decision | None:
    """A uniformly random collision-free push (no prediction)."""
    push = random_push(scene, table_z, torch.Generator().manual_seed(seed))
    return None if push is None else Decision(*push)


def evaluate_planning(
    policies: dict[str, Policy | tuple[Policy, View]],
    counts: Sequence[int],
    episodes: int,
    seed: int = 0,
    tasks: Sequence[str] = TASKS,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Every policy on ``episodes`` episodes per task and object count.

    Returns:
        ``rows``: per (task, objects, policy) the success rate, mean pushes of the successes
        and the decision time p50 (s); ``markdown``: the table.
    """
    rows = []
    players = {
        name: entry if isinstance(entry, tuple) else (entry, None)
        for name, entry in policies.items()
    }
    warm = draw_episode(tasks[0], counts[0], seed + 999_983)
    for policy, view in players.values():  # first calls load the compiled kernels: not timed
        play(warm, policy, max_pushes=1, view=view)
    for task in tasks:
        for count in counts:
            drawn = [draw_episode(task, count, seed + 7919 * count + 104729 * e + (task == "move"))
                     for e in range(episodes)]  # fmt: skip
            for name, (policy, view) in players.items():
                outcomes = [play(episode, policy, view=view) for episode in drawn]
                wins = [o for o in outcomes if o.success]
                times = [t for o in outcomes for t in o.decision_seconds]
                rows.append({
                    "task": task, "objects": count, "policy": name, "episodes": episodes,
                    "success": len(wins) / episodes,
                    "pushes": statistics.mean(o.pushes for o in wins) if wins else None,
                    "decision_p50_s": statistics.median(times) if times else None,
                })  # fmt: skip
                r = rows[-1]
                log(f"plan {task} {count} objects {name}: success {r['success']:.2f}, "
                    f"pushes {r['pushes']}, decision p50 {r['decision_p50_s']}")  # fmt: skip
    return {"rows": rows, "markdown": _table(rows)}


def _table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| task | objects | policy | episodes | success | pushes to success | decision p50 (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        pushes = "–" if r["pushes"] is None else f"{r['pushes']:.1f}"
        decision = "–" if r["decision_p50_s"] is None else f"{r['decision_p50_s']:.2f}"
        lines.append(
            f"| {r['task']} | {r['objects']} | {r['policy']} | {r['episodes']} | "
            f"{100 * r['success']:.0f} % | {pushes} | {decision} |"
        )
    return "\n".join(lines)


R_PATH_PRIORS = {"prior": (True,), "none": (False,), "both": (False, True)}


def run_plan_section(
    args: Any, dynamics: str, repulsion: RepulsionConfig, command: str, out: Path
) -> None:
    """``sqpd eval --sections plan``: the table, written into ``out`` (section ``plan``)."""
    from sqpd.models.checkpoints import load_dynamics, load_recognition, load_segmentation
    from sqpd.models.evaluation.report import section, write_sections
    from sqpd.models.pipeline import GTPipeline
    from sqpd.models.segmenters import make_segmenter

    threads = args.threads or torch.get_num_threads()  # before numba's threads change it
    ours = Planner(GTPipeline(load_dynamics(dynamics), repulsion))
    budget = PlanBudget(candidates=args.plan_candidates, horizon=1)
    no_repulsion = replace(budget, repulsion=False)
    policies: dict[str, Policy | tuple[Policy, View]] = {
        "ours, repulsion": planner_policy(ours, budget),
        "ours, no repulsion": planner_policy(ours, no_repulsion),
    }
    if args.official is not None:
        official = Planner(GTPipeline(load_dynamics(args.official), repulsion))
        policies["official network, repulsion"] = planner_policy(official, budget)
    priors = R_PATH_PRIORS[args.plan_prior]
    if args.plan_r_path:
        models = Path(args.models)
        network = load_segmentation(args.segmentation or str(models / "segmentation"))
        recogniser = RPipeline(
            make_segmenter(args.plan_segmenter, network),
            load_recognition(args.recognition or str(models / "recognition")), None,
        )  # fmt: skip
        for name, chosen in (("repulsion", budget), ("no repulsion", no_repulsion)):
            for prior in priors:
                label = f"ours, {name}, R path (camera{', prior' if prior else ''})"
                policies[label] = (planner_policy(ours, chosen), camera_view(recogniser, prior))
    policies["random pushes"] = random_policy
    counts = [int(c) for c in args.plan_objects.split(",") if c.strip()]
    tasks = [t.strip() for t in args.plan_tasks.split(",") if t.strip()]
    result = evaluate_planning(policies, counts, args.plan_episodes, tasks=tasks)
    result["threads"] = threads
    prior_note = {
        "prior": "recognised against the last push's prediction from the second push on (the "
        "prior of a closed loop, identities kept; a move target is the object continuing the "
        "last one)",
        "none": "recognised from each cloud alone (no prior)",
        "both": "recognised from each cloud alone, and (rows marked prior) against the last "
        "push's prediction from the second push on (identities kept; a move target is the "
        "object continuing the last one)",
    }[args.plan_prior]
    notes = (
        f"{args.plan_episodes} episodes per task and object count, the same scenes for every "
        f"row; at most {MAX_PUSHES} pushes; the planner: {args.plan_candidates} candidates of "
        "horizon 1 per decision (random shooting, as the official planner; push heights "
        "capped so as not to tip narrow objects over), re-planned after "
        "every push on the simulated objects' true shapes and poses (the GT path)"
        + (
            "; in the R-path rows on the objects recognised from the official camera's "
            f"2048-point cloud (segmenter `{args.plan_segmenter}`), {prior_note}; at the first "
            "push a move target is the recognised object nearest the true one; the R path "
            f"plans on the task made {100 * PERCEPTION_MARGIN:.0f} cm stricter (centres "
            f"τ + {100 * PERCEPTION_MARGIN:.0f} cm apart, a move's tolerance less "
            f"{100 * PERCEPTION_MARGIN:.0f} cm: its recognised centres err by up to ~1.5 cm) "
            "and is scored on the task itself; its decision time includes the recognition"
            if args.plan_r_path
            else "; the R path (camera) is not evaluated (--plan-r-path)"
        )
        + f". singulate: packed placements, every pair of "
        f"centres ≥ {SINGULATE_DISTANCE} m apart; move: one object's centre to a goal "
        f"{MOVE_DISTANCE[0]}–{MOVE_DISTANCE[1]} m away, within {MOVE_TOLERANCE} m; both keep "
        "every centre inside the workspace less 3 cm. Pushes to success: the mean over the "
        "successful episodes. Decision time: wall time of one planning call on this machine "
        f"({threads} torch thread(s) requested)."
    )
    write_sections(
        out, [section("plan", command, result["markdown"], result, notes, threads=threads)]
    )
    print(result["markdown"])
