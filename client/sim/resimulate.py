"""Re-simulating recorded pushes in MuJoCo with the friction unknown: the physical floor.

A push is close to deterministic once the objects, their masses and their friction are known.
A user who knows everything but the friction could re-simulate each push with friction drawn
from its range and average the outcomes; ``sqpd eval`` reports that as the row a learned model
is measured against (and, on data simulated by another engine, as the simulator a user would
pick instead of the network).

Inputs are the dataset's record fields (:data:`RESIMULATION_FIELDS`, one record per push);
outputs are world-frame positions (m) and quaternions (x, y, z, w). numpy and mujoco only.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.objects import KIND_CODES, Kind, MaterialRanges, ObjectSpec
from sqpd.client.sim.push import execute_push
from sqpd.client.sim.task import PushAction, yaw_quaternion
from sqpd.client.sim.world import Physics, PhysicsParams

F64 = NDArray[np.float64]

#: The record fields a re-simulation reads.
RESIMULATION_FIELDS = (
    "n_objects",
    "object_kind",
    "object_dims",
    "density",
    "positions_before",
    "quaternions_before",
    "push_object",
    "push_direction_index",
    "push_offset",
    "push_start",
    "push_distance",
    "push_speed",
)

#: Pushes per Ray task (:attr:`ResimulationConfig.ray`): a few seconds of simulation each at
#: 6 draws, so that a test split spreads over every node.
RAY_PUSHES_PER_TASK = 4

_KINDS: dict[int, Kind] = {code: kind for kind, code in KIND_CODES.items()}


@dataclass(frozen=True)
class ResimulationConfig:
    """How the unknown friction is handled.

    Attributes:
        draws: re-simulations per push, each with every object's friction drawn anew.
        seed: seed of the friction draws (push k uses its own stream from (seed, k)).
        materials: the range friction is drawn from (the training data's range).
        physics: the simulation settings (the generator's defaults).
        workers: processes (spawn-started); 1 runs in this process.
        ray: a Ray cluster's address (``local``, ``auto`` or ``host:port``; the extra
            ``ray``): the chunks of pushes run as Ray tasks there instead (``workers`` is
            then unused); the outcomes are the same, a push's draws depend on its index only.
    """

    draws: int = 6
    seed: int = 0
    materials: MaterialRanges = field(default_factory=MaterialRanges)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    workers: int = 1
    ray: str | None = None

    def __post_init__(self) -> None:
        if self.draws < 1:
            raise ValueError(f"draws must be >= 1, got {self.draws}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


def _yaw(q: F64) -> F64:
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.asarray(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def resimulate_push(
    record: Mapping[str, NDArray[np.generic]], config: ResimulationConfig, index: int
) -> tuple[F64, F64]:
    """The mean outcome of ``config.draws`` re-simulations of one recorded push.

    Returns:
        positions (N, 3): the mean over draws; quaternions (N, 4) xyzw: the recorded start
        orientation turned about world z by the circular mean of the draws' yaw changes (the
        objects stay upright in clean pushes). N = the record's ``n_objects``.
    """
    n = int(record["n_objects"])
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(index,)))
    pos0 = np.asarray(record["positions_before"], dtype=np.float64)[:n]
    quat0 = np.asarray(record["quaternions_before"], dtype=np.float64)[:n]
    dims = np.asarray(record["object_dims"], dtype=np.float64)
    kinds = np.asarray(record["object_kind"])
    density = np.asarray(record["density"], dtype=np.float64)
    action = PushAction(
        object_index=int(record["push_object"]),
        direction_index=int(record["push_direction_index"]),
        offset=float(record["push_offset"]),
        start=np.asarray(record["push_start"], dtype=np.float64),
        distance=float(record["push_distance"]),
        speed=float(record["push_speed"]),
    )
    positions, turn_sin, turn_cos = np.zeros((n, 3)), np.zeros(n), np.zeros(n)
    for _ in range(config.draws):
        objects = [
            ObjectSpec(
                _KINDS[int(kinds[i])],
                (float(dims[i, 0]), float(dims[i, 1]), float(dims[i, 2])),
                float(rng.uniform(*config.materials.friction)),
                float(density[i]),
            )
            for i in range(n)
        ]
        physics = Physics.build(objects, config.physics)
        physics.set_poses(pos0, quat0)
        execute_push(physics, action)
        pos1, quat1 = physics.poses()
        turn = _yaw(quat1) - _yaw(quat0)
        positions += pos1
        turn_sin += np.sin(turn)
        turn_cos += np.cos(turn)
    turn = np.arctan2(turn_sin, turn_cos)
    quaternions = np.stack([_turned(quat0[i], float(turn[i])) for i in range(n)])
    return positions / config.draws, quaternions


def _turned(q: F64, angle: float) -> F64:
    """q turned by ``angle`` (rad) about world z, xyzw."""
    x2, y2, z2, w2 = q
    x1, y1, z1, w1 = yaw_quaternion(np.array([angle]))[0]
    return np.array([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ])  # fmt: skip


def _resimulate_chunk(
    args: tuple[dict[str, NDArray[np.generic]], ResimulationConfig, int],
) -> tuple[F64, F64]:
    records, config, first = args
    count, slots = len(records["n_objects"]), records["positions_before"].shape[1]
    positions = np.zeros((count, slots, 3))
    quaternions = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (count, slots, 1))
    for k in range(count):
        row = {name: values[k] for name, values in records.items()}
        n = int(row["n_objects"])
        positions[k, :n], quaternions[k, :n] = resimulate_push(row, config, first + k)
    return positions, quaternions


def resimulate(
    records: Mapping[str, NDArray[np.generic]], config: ResimulationConfig, chunk: int = 32
) -> tuple[F64, F64]:
    """Re-simulate every record (fields :data:`RESIMULATION_FIELDS`, stacked over R records).

    Returns:
        positions (R, O, 3) and quaternions (R, O, 4) xyzw, padded slots (0, 0, 0) and
        (0, 0, 0, 1); record k's draws depend on (config.seed, k) only, not on the workers.
    """
    missing = [f for f in RESIMULATION_FIELDS if f not in records]
    if missing:
        raise ValueError(f"records lack the fields {missing}")
    total = len(records["n_objects"])
    if config.ray is not None:
        chunk = min(chunk, RAY_PUSHES_PER_TASK)
    tasks = [
        (
            {name: np.asarray(records[name])[k : k + chunk] for name in RESIMULATION_FIELDS},
            config,
            k,
        )
        for k in range(0, total, chunk)
    ]
    if config.ray is not None:
        from sqpd.client.sim.ray_cluster import map_ordered, ray_cluster

        with ray_cluster(config.ray):
            parts = map_ordered(_resimulate_chunk, tasks)
    elif config.workers == 1 or len(tasks) <= 1:
        parts = [_resimulate_chunk(t) for t in tasks]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(config.workers, len(tasks)), initializer=_worker_init) as pool:
            parts = pool.map(_resimulate_chunk, tasks)
    slots = np.asarray(records["positions_before"]).shape[1]
    if not parts:
        return np.zeros((0, slots, 3)), np.zeros((0, slots, 4))
    return np.concatenate([p for p, _ in parts]), np.concatenate([q for _, q in parts])


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
