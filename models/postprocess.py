"""Post-processing a prediction the way a user might instead of repulsion: physics.

:func:`mujoco_depenetrate` loads the predicted poses into MuJoCo on a table and steps until no
two objects penetrate deeper than 0.5 mm. ``sqpd eval`` reports it as one more row beside the
repulsion module, and ``bench/repulsion.py`` times it.

Every function takes one scene as a :class:`~sqpd.models.scene.SceneBatch` with B = 1 (world
frame, metres, quaternions x, y, z, w); padded slots (mask False) are ignored. Objects must be
upright boxes (e = (0.2, 0.2), a = half extents) or cylinders (e = (0.2, 1.0),
a = (r, r, h/2)). MuJoCo is imported when first used (the ``sim`` extra).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.scene import SceneBatch

F64 = NDArray[np.float64]

#: An object whose e2 is below this is a box (e2 = 0.2); at or above, a cylinder (e2 = 1.0).
CYLINDER_E2_THRESHOLD = 0.6


def check_one(scene_one: SceneBatch) -> list[int]:
    """The real slots of a B = 1 scene."""
    if scene_one.num_scenes != 1:
        raise ValueError(f"expected one scene (B = 1), got B = {scene_one.num_scenes}")
    return [int(k) for k in torch.nonzero(scene_one.mask[0]).flatten()]


# ---------------------------------------------------------------------------------------------
# Shapes as primitives


@dataclass(frozen=True)
class Primitive:
    """One object as an exact primitive.

    Attributes:
        kind: ``"box"`` or ``"cylinder"``.
        half: (3,) box half extents, or (radius, radius, half-height) of a cylinder, metres.
        position: (3,) centre, metres, world frame.
        quaternion: (4,) orientation (x, y, z, w), unit, world frame.
    """

    kind: str
    half: F64
    position: F64
    quaternion: F64


def primitives(scene_one: SceneBatch) -> list[Primitive]:
    """The real objects of one scene as boxes and cylinders (decided by e2), in slot order."""
    result = []
    for k in check_one(scene_one):
        e2 = float(scene_one.exponents[0, k, 1])
        q = scene_one.quaternions[0, k].detach().double().numpy()
        result.append(
            Primitive(
                kind="cylinder" if e2 >= CYLINDER_E2_THRESHOLD else "box",
                half=scene_one.sizes[0, k].detach().double().numpy(),
                position=scene_one.positions[0, k].detach().double().numpy(),
                quaternion=q / np.linalg.norm(q),
            )
        )
    return result


# ---------------------------------------------------------------------------------------------
# MuJoCo depenetration


@dataclass(frozen=True)
class MujocoResult:
    """What :func:`mujoco_depenetrate` returns; N is the scene's slot count.

    Attributes:
        positions: (N, 3) final positions, metres, world frame (padding unchanged).
        quaternions: (N, 4) final orientations (x, y, z, w), world frame.
        steps: physics steps taken.
        separated: whether no object–object contact was deeper than the threshold at the end.
        build_seconds: wall time to write and compile the MJCF, s.
        step_seconds: wall time of the stepping loop (including the contact checks), s.
    """

    positions: Tensor
    quaternions: Tensor
    steps: int
    separated: bool
    build_seconds: float
    step_seconds: float

    @property
    def seconds(self) -> float:
        """Total wall time, s: what a user pays to depenetrate one scene this way."""
        return self.build_seconds + self.step_seconds


def scene_mjcf(
    scene_one: SceneBatch, friction: float = 0.5, timestep: float = 0.002, table_z: float = 0.0
) -> str:
    """MJCF of one scene: a table box (top at ``table_z``) and each object on a free joint.

    Bodies, joints and geoms of object ``i`` (i-th real slot) are all named ``obj{i}``; the
    table geom is ``table``. Table and objects get sliding friction ``friction`` (MuJoCo takes
    the larger of a pair's), density 1000 kg/m³, default contact softness.
    """
    bodies = []
    for i, p in enumerate(primitives(scene_one)):
        x, y, z, w = p.quaternion
        if p.kind == "box":
            geom = f'type="box" size="{p.half[0]:.9f} {p.half[1]:.9f} {p.half[2]:.9f}"'
        else:
            geom = f'type="cylinder" size="{p.half[0]:.9f} {p.half[2]:.9f}"'
        pos = " ".join(f"{v:.9f}" for v in p.position)
        bodies.append(
            f'<body name="obj{i}" pos="{pos}" quat="{w:.9f} {x:.9f} {y:.9f} {z:.9f}">'
            f'<freejoint name="obj{i}"/>'
            f'<geom name="obj{i}" {geom} friction="{friction} 0.005 0.0001"/></body>'
        )
    return (
        f'<mujoco model="depenetrate"><option timestep="{timestep}"/><worldbody>'
        f'<geom name="table" type="box" size="1 1 0.05" pos="0 0 {table_z - 0.05}" '
        f'friction="{friction} 0.005 0.0001"/>' + "".join(bodies) + "</worldbody></mujoco>"
    )


def mujoco_depenetrate(
    scene_one: SceneBatch,
    threshold: float = 0.0005,
    max_steps: int = 2000,
    friction: float = 0.5,
    timestep: float = 0.002,
    table_z: float = 0.0,
) -> MujocoResult:
    """Depenetrate one scene by physics: load it into MuJoCo and step until objects separate.

    The objects start at rest at the given poses; MuJoCo's soft contacts push penetrating
    objects apart (under gravity, on the table). The check runs before every step: it stops
    as soon as no object–object contact has ``dist < −threshold``. MuJoCo is deterministic, so
    there is no seed.

    Args:
        scene_one: one scene (B = 1).
        threshold: allowed penetration of an object–object contact, metres (0.5 mm).
        max_steps: step cap.
        friction: table and object sliding friction.
        timestep: physics timestep, s.
        table_z: table top height, metres.

    Returns:
        Final poses (padding unchanged), steps, whether it separated, and wall times.
    """
    slots = check_one(scene_one)
    start = time.perf_counter()
    import mujoco

    model = mujoco.MjModel.from_xml_string(scene_mjcf(scene_one, friction, timestep, table_z))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    table = model.geom("table").id
    built = time.perf_counter()
    steps = 0
    separated = False
    while True:
        contacts = data.contact
        deep = (contacts.dist < -threshold) & (contacts.geom1 != table) & (contacts.geom2 != table)
        if not bool(deep.any()):
            separated = True
            break
        if steps >= max_steps:
            break
        mujoco.mj_step(model, data)
        steps += 1
    done = time.perf_counter()
    positions = scene_one.positions[0].detach().clone()
    quaternions = scene_one.quaternions[0].detach().clone()
    for i, k in enumerate(slots):
        qpos = data.joint(f"obj{i}").qpos  # x, y, z, qw, qx, qy, qz
        positions[k] = torch.as_tensor(qpos[:3], dtype=positions.dtype)
        quaternions[k] = torch.as_tensor(np.roll(qpos[3:7], -1), dtype=positions.dtype)
    return MujocoResult(positions, quaternions, steps, separated, built - start, done - built)
