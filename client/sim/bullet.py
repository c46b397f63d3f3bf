"""The same pushing world simulated by PyBullet: a second engine for a held-out test split.

``BulletPhysics`` has the interface of ``sqpd.client.sim.world.Physics`` (``Simulator``): the
same table box, objects (boxes and cylinders of the same masses), floor and tilted capsule
pusher, the same timestep (one Bullet step of ``params.timestep``, no substeps) and gravity.
World frame = robot base frame, metres; quaternions scalar-last (x, y, z, w), as PyBullet's.

Frictions: Bullet multiplies the two bodies' lateral frictions, so the table gets 1.0 and each
object max(its friction, ``params.table_friction``), which makes object–table friction exactly
MuJoCo's max rule; the pusher gets ``params.pusher_friction`` / 0.4 (0.4 = the middle of the
objects' friction range), so object–pusher friction is 0.075–0.125 around MuJoCo's 0.1; and
object–object friction is the product (≈ 0.16, as in the official PyBullet generator) where
MuJoCo takes the larger (≈ 0.4). Spinning and rolling frictions stay 0 (MuJoCo's condim 3).
The objects have Bullet's friction anchors: without them, sliding depends on the world axes (a
square box pushed through its face centre turns 6.6 ± 6.6° over the 8 push directions, with
them 0.7 ± 2.7°; MuJoCo 0.0°).

The pusher is a static (mass 0) body teleported to each commanded pose, like MuJoCo's mocap
body; it collides with the objects only. The camera needs geometry only: ``camera_view`` copies
the Bullet poses into a MuJoCo ``Physics`` of the same objects (the mirror) and returns it.

PyBullet runs in DIRECT mode, one client per instance (disconnected by ``close`` or on deletion).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pybullet
from numpy.typing import NDArray

from sqpd.client.sim.objects import ObjectSpec
from sqpd.client.sim.world import (
    PARKED,
    PUSHER_LENGTH,
    PUSHER_RADIUS,
    PUSHER_TILT,
    TABLE_CENTRE,
    TABLE_HALF,
    TABLE_TOP,
    Physics,
    PhysicsParams,
    settle_until_rest,
)

#: Bullet's friction of the table (object–table friction = the object's own lateral friction).
TABLE_LATERAL_FRICTION = 1.0
#: The pusher's friction is params.pusher_friction divided by this typical object friction.
TYPICAL_OBJECT_FRICTION = 0.4


class BulletPhysics:
    """A PyBullet scene and its state, with the interface of the MuJoCo ``Physics``.

    Attributes:
        objects: the object specs, in body order.
        params: the shared simulation settings.
        mirror: a MuJoCo Physics of the same objects, posed by ``camera_view``.
    """

    def __init__(self, objects: list[ObjectSpec], params: PhysicsParams) -> None:
        self.objects = objects
        self.params = params
        self.mirror = Physics.build(objects, params)
        self._time = 0.0
        self._client: int | None = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RuntimeError("could not start a PyBullet client")
        self._setup()

    @classmethod
    def build(cls, objects: list[ObjectSpec], params: PhysicsParams) -> BulletPhysics:
        """Create the bodies of ``objects`` (far above the table, at rest)."""
        return cls(objects, params)

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return getattr(pybullet, name)(*args, **kwargs, physicsClientId=self._client)

    def _body(
        self, mass: float, shape: int, pos: tuple[float, ...], friction: float, anchor: bool = False
    ) -> int:
        body = int(self._call("createMultiBody", mass, shape, basePosition=pos))
        self._call("changeDynamics", body, -1, lateralFriction=friction, frictionAnchor=anchor)
        return body

    def _setup(self) -> None:
        p, call = pybullet, self._call
        call("setGravity", 0.0, 0.0, self.params.gravity)
        call("setTimeStep", self.params.timestep)
        floor = self._body(0.0, call("createCollisionShape", p.GEOM_PLANE), (0, 0, 0), 1.0)
        table_shape = call("createCollisionShape", p.GEOM_BOX, halfExtents=TABLE_HALF)
        table_pos = (*TABLE_CENTRE, TABLE_TOP - TABLE_HALF[2])
        table = self._body(0.0, table_shape, table_pos, TABLE_LATERAL_FRICTION)
        self._bodies = []
        for i, spec in enumerate(self.objects):
            if spec.kind == "box":
                half = [d / 2.0 for d in spec.dims]
                shape = call("createCollisionShape", p.GEOM_BOX, halfExtents=half)
            else:
                r, _, h = spec.dims
                shape = call("createCollisionShape", p.GEOM_CYLINDER, radius=r, height=h)
            friction = max(spec.friction, self.params.table_friction)
            self._bodies.append(self._body(spec.mass, shape, (0.0, 0.0, 1.0 + i), friction, True))
        # Capsule along its own z, tilted so that the shaft leans back from the tip (the origin).
        lean = (-PUSHER_LENGTH * np.sin(PUSHER_TILT), 0.0, PUSHER_LENGTH * np.cos(PUSHER_TILT))
        pusher_shape = call(
            "createCollisionShape",
            p.GEOM_CAPSULE,
            radius=PUSHER_RADIUS,
            height=PUSHER_LENGTH,
            collisionFramePosition=[v / 2.0 for v in lean],
            collisionFrameOrientation=p.getQuaternionFromEuler((0.0, -PUSHER_TILT, 0.0)),
        )
        friction = self.params.pusher_friction / TYPICAL_OBJECT_FRICTION
        self._pusher = self._body(0.0, pusher_shape, PARKED, friction)
        for other in (floor, table):
            call("setCollisionFilterPair", self._pusher, other, -1, -1, 0)

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        client = getattr(self, "_client", None)  # absent when __init__ failed early
        if client is not None:
            pybullet.disconnect(physicsClientId=client)
            self._client = None

    def __del__(self) -> None:
        self.close()

    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return self._time

    def poses(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Object positions (N, 3) in m and quaternions (N, 4) xyzw, world frame."""
        states = [self._call("getBasePositionAndOrientation", b) for b in self._bodies]
        pos = np.array([s[0] for s in states], dtype=np.float64).reshape(-1, 3)
        quat = np.array([s[1] for s in states], dtype=np.float64).reshape(-1, 4)
        return pos, quat

    def set_poses(self, positions: NDArray[np.float64], quats_xyzw: NDArray[np.float64]) -> None:
        """Place the objects (positions (N, 3) m, quaternions (N, 4) xyzw) at rest."""
        for b, pos, quat in zip(self._bodies, positions, quats_xyzw, strict=True):
            self._call("resetBasePositionAndOrientation", b, pos.tolist(), quat.tolist())
            self._call("resetBaseVelocity", b, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])

    def set_pusher(self, tip: NDArray[np.float64] | tuple[float, ...], yaw: float = 0.0) -> None:
        """Put the pusher's tip centre at ``tip`` (3,) m, its shaft leaning back from yaw (rad)."""
        quat = (0.0, 0.0, float(np.sin(yaw / 2.0)), float(np.cos(yaw / 2.0)))
        self._call("resetBasePositionAndOrientation", self._pusher, [float(v) for v in tip], quat)

    def park_pusher(self) -> None:
        """Move the pusher far above the scene, out of reach."""
        self.set_pusher(PARKED)

    def pusher_touches(self, clearance: float = 0.0) -> bool:
        """Whether the pusher geometry comes within ``clearance`` (m) of any object."""
        for b in self._bodies:
            points = self._call("getClosestPoints", self._pusher, b, clearance + 0.01)
            if any(pt[8] < clearance for pt in points):
                return True
        return False

    def step(self, n: int = 1) -> None:
        """Advance n fixed timesteps."""
        for _ in range(n):
            self._call("stepSimulation")
        self._time += n * self.params.timestep

    def max_speed(self) -> float:
        """Largest absolute linear or angular velocity component of any object (m/s or rad/s)."""
        speeds = [self._call("getBaseVelocity", b) for b in self._bodies]
        return float(max((np.max(np.abs(np.concatenate(v))) for v in speeds), default=0.0))

    def settle(self, min_time: float = 0.1) -> float:
        """Step until all objects rest (speeds < ``params.settle_tol``); return the time (s)."""
        return settle_until_rest(self, min_time)

    def camera_view(self) -> Physics:
        """The MuJoCo mirror, posed as the Bullet objects are now."""
        self.mirror.set_poses(*self.poses())
        return self.mirror
