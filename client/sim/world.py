"""The MuJoCo world: table, upright objects and a kinematic pusher, with a thin Physics wrapper.

World frame = robot base frame, metres; quaternions returned by this module are scalar-last
(x, y, z, w) (MuJoCo itself stores w first). The table top is z = ``TABLE_TOP`` = 0.243, as in
the official generator; MuJoCo is indexed by name (``obj{i}``, ``obj{i}_geom``, ``pusher``).

The pusher is a capsule "finger" of radius ``PUSHER_RADIUS`` on a mocap body: its tip centre is
the mocap position and its shaft leans back 15° against the push direction, like the official
tilted Panda hand. It touches objects only (not the table) and is in geom group 3, which the
camera does not see.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim.objects import ObjectSpec

TABLE_TOP = 0.243
WORKSPACE_MIN = (0.149, -0.256, 0.243)
WORKSPACE_MAX = (0.661, 0.256, 0.435)
WORKSPACE_CENTRE = (0.405, 0.0)
# Official "high" table: 0.5 x 0.895 x 0.05 box centred at (0.405, -0.0375, 0.218).
TABLE_CENTRE = (0.405, -0.0375)
TABLE_HALF = (0.25, 0.4475, 0.025)
PUSHER_RADIUS = 0.006
PUSHER_LENGTH = 0.25
PUSHER_TILT = np.deg2rad(15.0)
PARKED = (0.0, 0.0, 3.0)


@dataclass(frozen=True)
class PhysicsParams:
    """Simulation settings shared by every scene (stored in the dataset manifest).

    timestep in s; gravity in m/s²; table_friction and pusher_friction without unit (MuJoCo uses
    the larger friction of a geom pair, and the pusher's own friction through its priority).
    """

    timestep: float = 0.002
    gravity: float = -9.81
    table_friction: float = 0.3
    pusher_friction: float = 0.1
    solref: tuple[float, float] = (0.01, 1.0)
    noslip_iterations: int = 0
    settle_tol: float = 2e-3
    settle_max_time: float = 3.0


def build_mjcf(objects: list[ObjectSpec], params: PhysicsParams) -> str:
    """MJCF text of the scene: floor, table, one free body per object (at the origin), pusher."""
    tx, ty = TABLE_CENTRE
    hx, hy, hz = TABLE_HALF
    sr = f"{params.solref[0]} {params.solref[1]}"
    bodies = []
    for i, spec in enumerate(objects):
        if spec.kind == "box":
            shape = 'type="box" size="{:.6f} {:.6f} {:.6f}"'.format(*(np.array(spec.dims) / 2))
        else:
            shape = f'type="cylinder" size="{spec.dims[0]:.6f} {spec.dims[2] / 2:.6f}"'
        bodies.append(
            f'<body name="obj{i}" pos="0 0 {1.0 + i}"><freejoint name="obj{i}_joint"/>'
            f'<geom name="obj{i}_geom" {shape} density="{spec.density:.6f}" '
            f'friction="{spec.friction:.6f} 0.002 0.0001" contype="3" conaffinity="3" '
            f'solref="{sr}" group="1"/></body>'
        )
    lean = (-PUSHER_LENGTH * np.sin(PUSHER_TILT), PUSHER_LENGTH * np.cos(PUSHER_TILT))
    return f"""<mujoco model="sqpd_push">
  <option timestep="{params.timestep}" gravity="0 0 {params.gravity}" integrator="implicitfast"
          noslip_iterations="{params.noslip_iterations}"/>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 0" contype="1" conaffinity="1"
          group="2"/>
    <geom name="table" type="box" size="{hx} {hy} {hz}" pos="{tx} {ty} {TABLE_TOP - hz}"
          friction="{params.table_friction} 0.002 0.0001" contype="1" conaffinity="1"
          solref="{sr}" group="0"/>
    {"".join(bodies)}
    <body name="pusher" mocap="true" pos="{PARKED[0]} {PARKED[1]} {PARKED[2]}">
      <geom name="pusher_geom" type="capsule" size="{PUSHER_RADIUS}"
            fromto="0 0 0 {lean[0]:.6f} 0 {lean[1]:.6f}" contype="2" conaffinity="2"
            friction="{params.pusher_friction} 0.002 0.0001" priority="1" group="3"/>
    </body>
  </worldbody>
</mujoco>
"""


class Simulator(Protocol):
    """What the task, the push and the episode use of a physics engine: ``Physics`` (MuJoCo) or
    ``sqpd.client.sim.bullet.BulletPhysics`` (PyBullet). Quaternions are scalar-last."""

    objects: list[ObjectSpec]
    params: PhysicsParams

    @property
    def time(self) -> float: ...
    def poses(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...
    def set_poses(
        self, positions: NDArray[np.float64], quats_xyzw: NDArray[np.float64]
    ) -> None: ...
    def set_pusher(
        self, tip: NDArray[np.float64] | tuple[float, ...], yaw: float = 0.0
    ) -> None: ...
    def park_pusher(self) -> None: ...
    def pusher_touches(self, clearance: float = 0.0) -> bool: ...
    def step(self, n: int = 1) -> None: ...
    def max_speed(self) -> float: ...
    def settle(self, min_time: float = 0.1) -> float: ...
    def camera_view(self) -> Physics:
        """A MuJoCo Physics showing the current object poses, for the ray-cast camera."""
        ...


def settle_until_rest(sim: Simulator, min_time: float = 0.1) -> float:
    """Step ``sim`` until all objects rest (speeds < ``params.settle_tol``, at most
    ``params.settle_max_time``); return the simulated time it took (s)."""
    dt = sim.params.timestep
    start = sim.time
    sim.step(max(1, round(min_time / dt)))
    chunk = max(1, round(0.02 / dt))
    while sim.max_speed() > sim.params.settle_tol and sim.time - start < sim.params.settle_max_time:
        sim.step(chunk)
    return sim.time - start


@dataclass
class Physics:
    """A compiled scene and its state; object poses go in and out scalar-last.

    Attributes:
        model, data: MuJoCo objects.
        objects: the object specs, in body order obj0, obj1, ...
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    objects: list[ObjectSpec]
    params: PhysicsParams
    object_geoms: NDArray[np.int32] = field(init=False)
    table_geom: int = field(init=False)
    pusher_geom: int = field(init=False)
    _qadr: NDArray[np.int64] = field(init=False)
    _vadr: NDArray[np.int64] = field(init=False)

    @classmethod
    def build(cls, objects: list[ObjectSpec], params: PhysicsParams) -> Physics:
        """Compile the MJCF of ``objects`` and reset the state (mj_resetData)."""
        model = mujoco.MjModel.from_xml_string(build_mjcf(objects, params))
        data = mujoco.MjData(model)
        mujoco.mj_resetData(model, data)
        return cls(model, data, objects, params)

    def __post_init__(self) -> None:
        m = self.model
        geom = mujoco.mjtObj.mjOBJ_GEOM
        n = len(self.objects)
        self.object_geoms = np.array(
            [mujoco.mj_name2id(m, geom, f"obj{i}_geom") for i in range(n)], dtype=np.int32
        )
        self.table_geom = mujoco.mj_name2id(m, geom, "table")
        self.pusher_geom = mujoco.mj_name2id(m, geom, "pusher_geom")
        joints = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_joint") for i in range(n)
        ]
        self._qadr = np.array([m.jnt_qposadr[j] for j in joints], dtype=np.int64)
        self._vadr = np.array([m.jnt_dofadr[j] for j in joints], dtype=np.int64)

    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    def poses(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Object positions (N, 3) in m and quaternions (N, 4) xyzw, world frame."""
        q = self.data.qpos
        pos = np.stack([q[a : a + 3] for a in self._qadr]) if len(self._qadr) else np.zeros((0, 3))
        wxyz = (
            np.stack([q[a + 3 : a + 7] for a in self._qadr])
            if len(self._qadr)
            else np.zeros((0, 4))
        )
        return pos.copy(), np.roll(wxyz, -1, axis=1)

    def set_poses(self, positions: NDArray[np.float64], quats_xyzw: NDArray[np.float64]) -> None:
        """Place the objects (positions (N, 3) m, quaternions (N, 4) xyzw) at rest."""
        for i, a in enumerate(self._qadr):
            self.data.qpos[a : a + 3] = positions[i]
            self.data.qpos[a + 3 : a + 7] = np.roll(quats_xyzw[i], 1)
        for v in self._vadr:
            self.data.qvel[v : v + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_pusher(self, tip: NDArray[np.float64] | tuple[float, ...], yaw: float = 0.0) -> None:
        """Put the pusher's tip centre at ``tip`` (3,) m, its shaft leaning back from yaw (rad)."""
        self.data.mocap_pos[0] = tip
        self.data.mocap_quat[0] = (np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0))

    def park_pusher(self) -> None:
        """Move the pusher far above the scene, out of reach and out of sight."""
        self.set_pusher(PARKED)

    def pusher_touches(self, clearance: float = 0.0) -> bool:
        """Whether the pusher geometry comes within ``clearance`` (m) of any object."""
        mujoco.mj_kinematics(self.model, self.data)
        for g in self.object_geoms:
            dist = mujoco.mj_geomDistance(
                self.model, self.data, self.pusher_geom, int(g), clearance + 0.01, None
            )
            if dist < clearance:
                return True
        return False

    def step(self, n: int = 1) -> None:
        """Advance n fixed timesteps."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def max_speed(self) -> float:
        """Largest absolute generalised velocity of any object (m/s or rad/s)."""
        if len(self._vadr) == 0:
            return 0.0
        return float(
            np.max(np.abs(np.concatenate([self.data.qvel[v : v + 6] for v in self._vadr])))
        )

    def settle(self, min_time: float = 0.1) -> float:
        """Step until all objects rest (speeds < ``params.settle_tol``); return the time (s)."""
        return settle_until_rest(self, min_time)

    def camera_view(self) -> Physics:
        """The camera casts its rays into this model itself."""
        return self
