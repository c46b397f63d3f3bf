"""Benchmark of push planning: decision time per plan, in process and through the service.

Run: ``python bench/planning.py [--quick]``. Scenes: 4 objects in the MuJoCo pushing world,
seeded episodes of ``sqpd eval --sections plan`` (``singulate``: packed placements; ``move``:
a goal 6–12 cm away), perceived as the GT path (true shapes, upright poses). Budgets: 300
candidates of horizon 1 (the official planner's moving and singulation setting) and 500 of
horizon 3 (its grasp-by-pushing setting), repulsion on, one torch thread.

- ``planner``: :meth:`sqpd.models.planning.Planner.plan` in this process (the bundled
  dynamics checkpoint, float32 as the service): p50 and p90 over the scenes, and where the
  time went (predict = the batched pipeline calls, collision = the pusher check);
- ``loop``: the baseline in the same process, the same planner fed one candidate per call, as
  the official planner builds and predicts each candidate in a Python loop; its cost per
  candidate against the batched one is the ratio;
- ``service``: ``POST /v1/plan`` on a real service (``tests.service.helpers.ServiceProcess``:
  uvicorn in a spawned process, the bundled models, torch_threads 1), client wall time.

Prints Markdown tables, the targets (p50 ≤ 0.5 s for 300 × 1 and ≤ 2 s for 500 × 3, 4 objects)
with measured / target, the load average and the CPU other processes used while timing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make ``bench`` and ``tests`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


from bench.repulsion import OtherLoad, machine, quantile, table
from sqpd.client.http import SqpdClient
from sqpd.client.sim.world import TABLE_TOP
from sqpd.models.checkpoints import load_dynamics, load_repulsion_config
from sqpd.models.evaluation.planning import draw_episode, perceive
from sqpd.models.pipeline import GTPipeline
from sqpd.models.planning import PlanBudget, Planner, PlanTask
from sqpd.models.scene import SceneBatch
from sqpd.models.threads import set_torch_threads
from sqpd.service.core import _wire_objects as wire_objects
from sqpd.service.loading import BUNDLED
from sqpd.service.planning import wire_task
from sqpd.service.settings import Settings

OBJECTS = 4
BUDGETS = ((300, 1), (500, 3))
TARGETS_S = {(300, 1): 0.5, (500, 3): 2.0}
TASKS = ("singulate", "move")


def scenes(count: int) -> list[tuple[str, SceneBatch, PlanTask]]:
    """``count`` seeded 4-object scenes per task, perceived as the GT path."""
    from sqpd.client.sim.world import Physics, PhysicsParams

    out = []
    for task in TASKS:
        for i in range(count):
            episode = draw_episode(task, OBJECTS, 5000 + i)
            physics = Physics.build(episode.objects, PhysicsParams())
            physics.set_poses(episode.positions, episode.quaternions)
            out.append((task, perceive(episode.objects, physics), episode.task))
    return out


def time_planner(
    planner: Planner, cases: list[tuple[str, SceneBatch, PlanTask]], candidates: int, horizon: int
) -> dict[str, Any]:
    totals, stages = [], {"predict": 0.0, "collision": 0.0}
    predictions = 0
    for i, (_task, scene, task) in enumerate(cases):
        result = planner.plan(scene, TABLE_TOP, task, PlanBudget(candidates, horizon, seed=i))
        totals.append(result.seconds["total"])
        for k in stages:
            stages[k] += result.seconds.get(k, 0.0)
        predictions += result.predictions
    return {"p50": statistics.median(totals), "p90": quantile(totals, 0.9),
            "stages": {k: v / sum(totals) for k, v in stages.items()},
            "per_candidate": sum(totals) / (len(cases) * candidates),
            "predictions": predictions / len(cases)}  # fmt: skip


def time_loop(
    planner: Planner, case: tuple[str, SceneBatch, PlanTask], candidates: int, horizon: int
) -> float:
    """Seconds per candidate when each candidate is its own planner call (the loop)."""
    _task, scene, task = case
    began = time.perf_counter()
    for i in range(candidates):
        planner.plan(scene, TABLE_TOP, task, PlanBudget(1, horizon, seed=i, top=1))
    return (time.perf_counter() - began) / candidates


def time_service(
    cases: list[tuple[str, SceneBatch, PlanTask]], candidates: int, horizon: int, url: str
) -> float:
    times = []
    with SqpdClient(url, timeout=120) as client:
        for i, (_task, scene, task) in enumerate(cases):
            began = time.perf_counter()
            client.plan(
                objects=wire_objects(scene)[0],
                task=wire_task(task),
                table_z=TABLE_TOP,
                budget={"candidates": candidates, "horizon": horizon, "seed": i},
            )
            times.append(time.perf_counter() - began)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 scenes per task, short loop")
    parser.add_argument("--scenes", type=int, default=None, help="scenes per task (10)")
    parser.add_argument("--no-service", action="store_true", help="skip the service rows")
    args = parser.parse_args(argv)
    count = args.scenes or (2 if args.quick else 10)
    loop_share = 10 if args.quick else 1  # the loop runs candidates / loop_share calls
    set_torch_threads(1)
    print("# Planning benchmark\n")
    print(f"- machine: {machine()}")
    print(
        f"- command: `python bench/planning.py{' --quick' if args.quick else ''}`; "
        f"{count} scenes per task ({', '.join(TASKS)}), {OBJECTS} objects, repulsion on"
    )
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    planner = Planner(GTPipeline(load_dynamics(BUNDLED / "dynamics"),
                                 load_repulsion_config(BUNDLED / "repulsion")))  # fmt: skip
    cases = scenes(count)
    planner.plan(cases[0][1], TABLE_TOP, cases[0][2], PlanBudget(50))  # warm-up (kernels)
    rows, measured = [], {}
    for candidates, horizon in BUDGETS:
        meter = OtherLoad()
        ours = time_planner(planner, cases, candidates, horizon)
        loop = time_loop(planner, cases[0], candidates // loop_share, horizon)
        load = meter.cores()
        measured[(candidates, horizon)] = ours["p50"]
        rows.append([
            f"{candidates} × {horizon}", f"{ours['p50']:.3f}", f"{ours['p90']:.3f}",
            f"{ours['predictions']:.0f}", f"{100 * ours['stages']['predict']:.0f} %",
            f"{100 * ours['stages']['collision']:.0f} %",
            f"{1e3 * ours['per_candidate']:.2f}", f"{1e3 * loop:.1f}",
            f"{loop / ours['per_candidate']:.1f}", f"{load:.2f}",
        ])  # fmt: skip
    print()
    print(
        table(
            [
                "candidates × horizon",
                "planner p50 (s)",
                "p90 (s)",
                "predictions per plan",
                "predict share",
                "collision share",
                "ms per candidate",
                "loop ms per candidate",
                "loop / batched",
                "other load (cores)",
            ],
            rows,
        )
    )
    if not args.no_service:
        from tests.service.helpers import ServiceProcess, free_port

        process = ServiceProcess(Settings(port=free_port(), zenoh_enabled=False)).start()
        try:
            process.wait()
            service = {b: time_service(cases, *b, process.url) for b in BUDGETS}
        finally:
            process.stop()
        print()
        print(
            table(
                [
                    "candidates × horizon",
                    "POST /v1/plan p50 (s)",
                    "in-process p50 (s)",
                    "service / in-process",
                ],
                [
                    [
                        f"{c} × {h}",
                        f"{service[(c, h)]:.3f}",
                        f"{measured[(c, h)]:.3f}",
                        f"{service[(c, h)] / measured[(c, h)]:.2f}",
                    ]
                    for c, h in BUDGETS
                ],
            )
        )
    print("\nTargets (planner p50, one thread):")
    for budget, target in TARGETS_S.items():
        value = measured[budget]
        verdict = "met" if value <= target else "missed"
        print(f"- {budget[0]} × {budget[1]}: {value:.3f} s / {target} s = "
              f"{value / target:.2f} ({verdict})")  # fmt: skip
    print(f"\n- load average at end (1/5/15 min): {os.getloadavg()}")
    if args.quick:
        print("- --quick: the loop baseline ran a tenth of the candidates")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
