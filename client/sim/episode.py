"""One scene from its seed: objects, placement, settling, clouds and a sequence of pushes.

Every record (one push) holds fixed-shape arrays, objects padded to the scene's ``slots`` (O:
4, or up to 6 for scenes of more objects); the keys
and shapes are listed in ``sqpd.client.sim.dataset_format.RECORD_FIELDS``. World frame = robot
base frame, metres, quaternions scalar-last (x, y, z, w).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.camera import Camera, CloudConfig, RayCamera, official_camera, resample
from sqpd.client.sim.objects import (
    KIND_CODES,
    MaterialRanges,
    ObjectSpec,
    SizeSet,
    sample_object,
    sample_surface,
)
from sqpd.client.sim.push import PushStatus, classify, execute_push, tilt_angles
from sqpd.client.sim.task import (
    PlacementConfig,
    PushAction,
    sample_placement,
    sample_push,
    yaw_quaternion,
)
from sqpd.client.sim.world import Physics, PhysicsParams, Simulator

#: The most objects a scene may have.
MAX_OBJECTS = 6
#: Object slots of a record unless the scene has more objects: format version 1 pads to 4, and
#: datasets of up to 4 objects keep those bytes.
DEFAULT_SLOTS = 4
Record = dict[str, NDArray[np.generic]]
#: The physics engine of a scene: MuJoCo (``Physics``) or PyBullet (``BulletPhysics``).
Engine = Literal["mujoco", "pybullet"]
ENGINES: tuple[Engine, ...] = ("mujoco", "pybullet")


@dataclass(frozen=True)
class SceneConfig:
    """Everything that, with a seed, determines a scene (stored in the dataset manifest).

    Attributes:
        n_objects: 1..6.
        slots: object slots of a record (≥ n_objects); every array is padded to it.
        size_set: "known" (official training sizes) or "unknown" (validation/test sizes).
        pushes: consecutive pushes on the scene (a sequence; 1 = single-step data).
        push_distance: m; push_speed: m/s.
        surface_points: samples of each object's true surface.
        min_visible_points: each object needs this many raw camera points before the first push,
            else the placement is re-drawn.
    """

    n_objects: int
    slots: int = DEFAULT_SLOTS
    size_set: SizeSet = "known"
    pushes: int = 1
    push_distance: float = 0.10
    push_speed: float = 0.075
    surface_points: int = 512
    min_visible_points: int = 100
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    materials: MaterialRanges = field(default_factory=MaterialRanges)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    cloud: CloudConfig = field(default_factory=CloudConfig)
    cameras: tuple[Camera, ...] = (official_camera(),)

    def __post_init__(self) -> None:
        if not 1 <= self.n_objects <= MAX_OBJECTS:
            raise ValueError(f"objects per scene must be in 1..{MAX_OBJECTS}, got {self.n_objects}")
        if not self.n_objects <= self.slots <= MAX_OBJECTS:
            raise ValueError(f"slots must be in {self.n_objects}..{MAX_OBJECTS}, got {self.slots}")
        if self.pushes < 1:
            raise ValueError(f"pushes per scene must be at least 1, got {self.pushes}")


@dataclass
class CostSplit:
    """Wall-clock seconds spent per stage (physics, camera, writing)."""

    physics: float = 0.0
    camera: float = 0.0
    writing: float = 0.0

    @contextmanager
    def measure(self, stage: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            setattr(self, stage, getattr(self, stage) + time.perf_counter() - t)

    def add(self, other: CostSplit) -> None:
        self.physics += other.physics
        self.camera += other.camera
        self.writing += other.writing


@functools.lru_cache(maxsize=4)
def _ray_camera(cameras: tuple[Camera, ...], cloud: CloudConfig) -> RayCamera:
    return RayCamera(list(cameras), cloud)


def scene_rng(seed: int, split_code: int, scene_index: int) -> np.random.Generator:
    """The Generator of one scene: independent of worker count, shard size and order."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(split_code, scene_index)))


class _Scan:
    """A raw scan and the number of points seen of each object (slots,)."""

    def __init__(self, points: NDArray[np.float64], labels: NDArray[np.int16], slots: int) -> None:
        self.points, self.labels = points, labels
        self.visible = np.bincount(labels, minlength=slots + 1)[1 : slots + 1]


def build_physics(objects: list[ObjectSpec], params: PhysicsParams, engine: Engine) -> Simulator:
    """The scene in ``engine`` (pybullet is imported only here, when asked for)."""
    if engine == "pybullet":
        from sqpd.client.sim.bullet import BulletPhysics

        return BulletPhysics.build(objects, params)
    if engine != "mujoco":
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    return Physics.build(objects, params)


def _place(
    cfg: SceneConfig, rng: np.random.Generator, cost: CostSplit, camera: RayCamera, engine: Engine
) -> tuple[Simulator, _Scan]:
    for _ in range(20):
        objects = [sample_object(rng, cfg.size_set, cfg.materials) for _ in range(cfg.n_objects)]
        with cost.measure("physics"):
            physics = build_physics(objects, cfg.physics, engine)
        for _ in range(10):
            with cost.measure("physics"):
                try:
                    pos, yaw = sample_placement(objects, rng, cfg.placement)
                except RuntimeError:  # these objects do not fit the square: draw others
                    break
                physics.set_poses(pos, yaw_quaternion(yaw))
                physics.settle()
                p1, q1 = physics.poses()
            if np.any(tilt_angles(q1) > np.deg2rad(2.0)) or np.any(
                np.abs(p1[:, 2] - pos[:, 2]) > 0.002
            ):
                continue
            with cost.measure("camera"):
                scan = _Scan(*camera.scan(physics.camera_view(), rng), cfg.slots)
            if np.all(scan.visible[: cfg.n_objects] >= cfg.min_visible_points):
                return physics, scan
    raise RuntimeError("no acceptable placement found in 200 draws")


def _pad(values: NDArray[np.float64], fill: tuple[float, ...], slots: int) -> NDArray[np.float64]:
    out = np.tile(np.array(fill, dtype=np.float64), (slots, 1))
    out[: len(values)] = values.reshape(len(values), -1)
    return out


def _object_fields(objects: list[ObjectSpec], slots: int) -> Record:
    n = len(objects)
    kinds = np.zeros(slots, dtype=np.int8)
    kinds[:n] = [KIND_CODES[o.kind] for o in objects]

    def scalar(values: list[float]) -> NDArray[np.float64]:
        return _pad(np.array(values), (0.0,), slots)[:, 0]

    return {
        "n_objects": np.array(n, dtype=np.int8),
        "object_kind": kinds,
        "object_dims": _pad(np.array([o.dims for o in objects]), (0.0, 0.0, 0.0), slots),
        "sq_size": _pad(np.array([o.sq_size for o in objects]), (0.0, 0.0, 0.0), slots),
        "sq_exponents": _pad(np.array([o.sq_exponents for o in objects]), (0.0, 0.0), slots),
        "friction": scalar([o.friction for o in objects]),
        "density": scalar([o.density for o in objects]),
        "mass": scalar([o.mass for o in objects]),
    }


def _quat_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _surface(
    objects: list[ObjectSpec],
    pos: NDArray[np.float64],
    quat: NDArray[np.float64],
    count: int,
    rng: np.random.Generator,
    slots: int,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    pts = np.zeros((slots, count, 3), dtype=np.float32)
    nrm = np.zeros((slots, count, 3), dtype=np.float32)
    for i, spec in enumerate(objects):
        p, n = sample_surface(spec, count, rng)
        rot = _quat_matrix(quat[i])
        pts[i] = p @ rot.T + pos[i]
        nrm[i] = n @ rot.T
    return pts, nrm


def _cloud(scan: _Scan, count: int, rng: np.random.Generator, tag: str) -> Record:
    """The resampled cloud; an empty scan (everything fell off the table or out of the crop)
    is stored as zeros with label -1 and ``cloud_raw_count_<tag>`` = 0."""
    if len(scan.points) == 0:
        pts, lab = np.zeros((count, 3)), np.full(count, -1, dtype=np.int16)
    else:
        pts, lab = resample(scan.points, scan.labels, count, rng)
    return {
        f"cloud_{tag}": pts.astype(np.float32),
        f"labels_{tag}": lab.astype(np.int8),
        f"cloud_raw_count_{tag}": np.array(len(scan.points), dtype=np.int32),
        f"visible_points_{tag}": scan.visible.astype(np.int32),
    }


def simulate_scene(
    cfg: SceneConfig,
    seed: int,
    split_code: int,
    scene_index: int,
    cost: CostSplit | None = None,
    engine: Engine = "mujoco",
) -> list[Record]:
    """All push records of one scene (``cfg.pushes`` of them, in order), simulated by ``engine``.

    A push whose outcome is not OK (tipped, dropped, left the workspace, no valid start) is
    recorded with its status; the scene is then put back in its state before that push and the
    sequence goes on from there.
    """
    cost = cost if cost is not None else CostSplit()
    rng = scene_rng(seed, split_code, scene_index)
    camera = _ray_camera(cfg.cameras, cfg.cloud)
    physics, scan = _place(cfg, rng, cost, camera, engine)
    objects = physics.objects
    common = _object_fields(objects, cfg.slots)
    common["scene_index"] = np.array(scene_index, dtype=np.int64)
    common["camera_intrinsics"] = np.stack([c.intrinsics.matrix() for c in cfg.cameras])
    common["camera_extrinsics"] = np.stack([c.extrinsics.matrix() for c in cfg.cameras])
    records: list[Record] = []
    for step in range(cfg.pushes):
        pos0, quat0 = physics.poses()
        with cost.measure("camera"):
            surf, nrm = _surface(objects, pos0, quat0, cfg.surface_points, rng, cfg.slots)
            before = _cloud(scan, cfg.cloud.n_points, rng, "before")
        with cost.measure("physics"):
            action = sample_push(physics, rng, cfg.push_distance, cfg.push_speed)
            if action is not None:
                execute_push(physics, action)
            pos1, quat1 = physics.poses()
        if action is None:
            status, moved, scan_after = PushStatus.NO_START, False, scan
        else:
            status, moved = classify(pos0, quat0, pos1, quat1)
            with cost.measure("camera"):
                scan_after = _Scan(*camera.scan(physics.camera_view(), rng), cfg.slots)
        with cost.measure("camera"):
            after = _cloud(scan_after, cfg.cloud.n_points, rng, "after")
        rec = dict(common)
        rec.update(before)
        rec.update(after)
        rec.update(
            step=np.array(step, dtype=np.int16),
            status=np.array(int(status), dtype=np.int8),
            moved=np.array(moved),
            positions_before=_pad(pos0, (0.0, 0.0, 0.0), cfg.slots),
            quaternions_before=_pad(quat0, (0.0, 0.0, 0.0, 1.0), cfg.slots),
            positions_after=_pad(pos1, (0.0, 0.0, 0.0), cfg.slots),
            quaternions_after=_pad(quat1, (0.0, 0.0, 0.0, 1.0), cfg.slots),
            surface_points=surf,
            surface_normals=nrm,
        )
        rec.update(_push_fields(action, cfg))
        records.append(rec)
        if status == PushStatus.OK:
            scan = scan_after
        else:
            with cost.measure("physics"):
                physics.set_poses(pos0, quat0)
    return records


def _push_fields(action: PushAction | None, cfg: SceneConfig) -> Record:
    if action is not None:
        return {
            "push_object": np.array(action.object_index, dtype=np.int8),
            "push_direction_index": np.array(action.direction_index, dtype=np.int8),
            "push_angle": np.array(action.angle),
            "push_offset": np.array(action.offset),
            "push_start": action.start.astype(np.float64),
            "push_direction": action.direction,
            "push_distance": np.array(action.distance),
            "push_speed": np.array(action.speed),
        }
    return {
        "push_object": np.array(-1, dtype=np.int8),
        "push_direction_index": np.array(-1, dtype=np.int8),
        "push_angle": np.array(np.nan),
        "push_offset": np.array(np.nan),
        "push_start": np.full(3, np.nan),
        "push_direction": np.full(3, np.nan),
        "push_distance": np.array(0.0),
        "push_speed": np.array(cfg.push_speed),
    }
