"""``sqpd demo --task singulate|move``: one closed-loop planning episode through the service.

A seeded MuJoCo scene and task (as ``sqpd eval --sections plan`` draws them); at most 10 times
the simulated objects are sent to ``plan`` (GT path), the best candidate's first push is
executed in MuJoCo, and a PNG is written per push: the scene before with the chosen push, the
plan's predicted outcome and the simulated one (the goal drawn for ``move``). World frame from
above, metres.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from sqpd.client.sim.push import execute_push
from sqpd.client.sim.task import PushAction
from sqpd.client.sim.world import TABLE_TOP, Physics, PhysicsParams
from sqpd.models.evaluation.figures import (
    draw_objects,
    draw_push,
    draw_reference,
    push_segment,
    square_limits,
    style_panel,
)
from sqpd.models.evaluation.planning import MAX_PUSHES, PUSH_SPEED, draw_episode, perceive
from sqpd.models.planning import PlanTask
from sqpd.service.core import _wire_objects
from sqpd.service.demo.run import DemoOptions, open_service
from sqpd.service.planning import wire_task

PANELS = ("before, the chosen push", "predicted by the plan", "simulated")


def _figure(
    path: Path, sizes: np.ndarray, exponents: np.ndarray, stages: list[tuple[np.ndarray, ...]],
    push: tuple[np.ndarray, np.ndarray], task: PlanTask, title: str,
) -> None:  # fmt: skip
    figure = Figure(figsize=(13.5, 4.8), dpi=100)
    FigureCanvasAgg(figure)
    points = [p[:, :2] for p, _q in stages] + [push_segment(*push)]
    if task.move is not None:
        points.append(np.array([task.move.position]))
    limits = square_limits(points)
    for k, (name, (positions, quaternions)) in enumerate(zip(PANELS, stages, strict=True)):
        ax = figure.add_subplot(1, 3, k + 1)
        draw_objects(ax, sizes, exponents, positions, quaternions)
        if k == 0:
            draw_push(ax, *push)
        else:
            draw_reference(ax, sizes, exponents, stages[0][0], stages[0][1], ":")
        if task.move is not None:
            goal = task.move.position
            ax.plot([goal[0]], [goal[1]], marker="x", color="black", markersize=10)
            ax.add_patch(_circle(goal, task.move.tolerance))
        ax.set_title(name)
        style_panel(ax, limits)
    figure.suptitle(title)
    figure.savefig(path)


def _circle(centre: tuple[float, float], radius: float) -> Circle:
    return Circle(centre, radius, fill=False, linestyle="--", color="black", linewidth=0.8)


def run_plan_demo(options: DemoOptions, task: str, objects: int, candidates: int) -> int:
    """Play one episode through the service; 0 when the task holds at the end, else 1."""
    episode = draw_episode(task, objects, options.seed)
    physics = Physics.build(episode.objects, PhysicsParams())
    physics.set_poses(episode.positions, episode.quaternions)
    sizes = np.stack([o.sq_size for o in episode.objects])
    exponents = np.stack([o.sq_exponents for o in episode.objects])
    options.out_dir.mkdir(parents=True, exist_ok=True)
    wire = wire_task(episode.task)
    with open_service(options) as (client, where):
        print(f"{task}: {objects} objects, seed {options.seed}, {candidates} candidates per "
              f"decision, through the {where}")  # fmt: skip
        for step in range(MAX_PUSHES + 1):
            scene = perceive(episode.objects, physics)
            if bool(episode.task.holds(scene.positions, scene.quaternions, scene.mask)[0]):
                print(f"the task holds after {step} pushes")
                return 0
            if step == MAX_PUSHES:
                break
            began = time.perf_counter()
            answer = client.plan(
                objects=_wire_objects(scene)[0], task=wire, table_z=TABLE_TOP,
                budget={"candidates": candidates, "seed": options.seed * 1000 + step},
            )  # fmt: skip
            seconds = time.perf_counter() - began
            if not answer.candidates:
                print("every candidate push collides: stopped")
                return 1
            best = answer.candidates[0].steps[0]
            start = np.array(best.push.push.start)
            direction = np.array(best.push.push.direction)
            before = physics.poses()
            action = PushAction(best.push.object, best.push.direction_index, best.push.offset,
                                start, 0.10, PUSH_SPEED)  # fmt: skip
            execute_push(physics, action)
            physics.settle()
            predicted = (np.array([p.position for p in best.poses]),
                         np.array([p.orientation for p in best.poses]))  # fmt: skip
            truth = perceive(episode.objects, physics)
            score = float(episode.task.score(truth.positions, truth.quaternions, truth.mask)[0])
            path = options.out_dir / f"sqpd_plan_{task}_step_{step:02d}.png"
            _figure(path, sizes, exponents, [before, predicted, physics.poses()],
                    (start, direction), episode.task,
                    f"{task}, push {step + 1}: score {answer.score_now:.3f} → predicted "
                    f"{best.score:.3f}, simulated {score:.3f}")  # fmt: skip
            print(f"push {step + 1}: object {best.push.object}, direction "
                  f"{best.push.direction_index}·45°, score {answer.score_now:.3f} → predicted "
                  f"{best.score:.3f}, simulated {score:.3f}; decision {1e3 * seconds:.0f} ms; "
                  f"{path}")  # fmt: skip
    print(f"the task does not hold after {MAX_PUSHES} pushes")
    return 1
