"""``sqpd data generate --ray ADDRESS``: the scenes simulated by Ray tasks, the shards written
by the driver.

Each missing shard is cut into chunks of at most :data:`SCENES_PER_TASK` scenes, one Ray task
each (:func:`~sqpd.client.sim.generate.simulate_scenes`: a scene's arrays depend only on the
dataset seed, the split and the scene index, not on where it runs). This process collects the
chunks, and once a shard's are all back writes it and its sidecar as a local run would
(:func:`~sqpd.client.sim.generate.write_shard`): the same bytes, the same sha256. The settings
check, resuming (complete shards are skipped) and the manifest stay in
:func:`~sqpd.client.sim.generate.generate`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from sqpd.client.sim.episode import CostSplit, Record
from sqpd.client.sim.generate import (
    GenerateConfig,
    ShardResult,
    ShardTask,
    generate,
    simulate_scenes,
    write_shard,
)
from sqpd.client.sim.ray_cluster import TASK_TIMEOUT_S, map_unordered, ray_cluster

#: Scenes per Ray task: small enough to spread a shard over the nodes, large enough that a
#: task (about 1 ms of Ray overhead) simulates for far longer than it waits.
SCENES_PER_TASK = 10

Chunk = tuple[ShardTask, int, int]


def _simulate_chunk(chunk: Chunk) -> tuple[list[Record], CostSplit]:
    task, first, count = chunk
    return simulate_scenes(task, first, count)


def chunks(tasks: list[ShardTask], scenes_per_task: int = SCENES_PER_TASK) -> list[Chunk]:
    """Every shard task's scenes as (task, first scene, count) chunks, in order."""
    return [
        (task, first, min(scenes_per_task, task.first + task.count - first))
        for task in tasks
        for first in range(task.first, task.first + task.count, scenes_per_task)
    ]


def run_on_ray(
    tasks: list[ShardTask],
    scenes_per_task: int = SCENES_PER_TASK,
    timeout_s: float = TASK_TIMEOUT_S,
) -> Iterator[ShardResult]:
    """Make ``tasks``' shards with the scenes simulated on the connected Ray cluster; yield
    each shard once written (in the order they complete)."""
    work = chunks(tasks, scenes_per_task)
    outstanding = {id(task): sum(1 for c in work if c[0] is task) for task in tasks}
    parts: dict[int, dict[int, tuple[list[Record], CostSplit]]] = {id(t): {} for t in tasks}
    for k, result in map_unordered(_simulate_chunk, work, timeout_s):
        task, first, _ = work[k]
        parts[id(task)][first] = result
        outstanding[id(task)] -= 1
        if outstanding[id(task)]:
            continue
        done = parts.pop(id(task))
        cost = CostSplit()
        records: list[Record] = []
        for first_scene in sorted(done):
            chunk_records, chunk_cost = done[first_scene]
            records.extend(chunk_records)
            cost.add(chunk_cost)
        yield write_shard(task, records, cost)


def generate_on_ray(cfg: GenerateConfig, address: str) -> tuple[dict[str, Any], CostSplit]:
    """:func:`~sqpd.client.sim.generate.generate` with the scenes simulated on the Ray cluster
    at ``address`` (see :mod:`sqpd.client.sim.ray_cluster`)."""
    with ray_cluster(address):
        return generate(cfg, runner=run_on_ray)


__all__ = ["SCENES_PER_TASK", "chunks", "generate_on_ray", "run_on_ray"]
