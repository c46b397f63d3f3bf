"""Post-processing a prediction the way a user might instead of repulsion: physics or geometry.

* :func:`mujoco_depenetrate` loads the predicted poses into MuJoCo on a table and steps until no
  two objects penetrate deeper than 0.5 mm.
* :func:`min_translation_separate` slides objects apart in the table plane by python-fcl's exact
  penetration depths and contact normals until no pair penetrates deeper than 0.5 mm.

``sqpd eval`` reports both as rows beside the repulsion module; ``bench/repulsion.py`` times
MuJoCo and judges every method with the exact pairwise depths of :func:`pair_penetration_depths`.

Every function takes one scene as a :class:`~sqpd.models.scene.SceneBatch` with B = 1 (world
frame, metres, quaternions x, y, z, w); padded slots (mask False) are ignored. Objects must be
upright boxes (e = (0.2, 0.2), a = half extents) or cylinders (e = (0.2, 1.0),
a = (r, r, h/2)). MuJoCo is imported when first used (the ``sim`` extra); python-fcl is part of
the ``models`` extra.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import fcl
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.poses import yaw_from_quaternion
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


# ---------------------------------------------------------------------------------------------
# Exact penetration (python-fcl)


def fcl_object(p: Primitive) -> fcl.CollisionObject:
    """``p`` as a python-fcl Box or Cylinder at its pose."""
    shape = (
        fcl.Box(*(2 * p.half))
        if p.kind == "box"
        else fcl.Cylinder(float(p.half[0]), float(2 * p.half[2]))
    )
    x, y, z, w = p.quaternion
    return fcl.CollisionObject(shape, fcl.Transform(np.array([w, x, y, z]), p.position))


def pair_contacts(
    objects: Sequence[fcl.CollisionObject],
) -> dict[tuple[int, int], tuple[float, F64]]:
    """The deepest contact of every penetrating unordered pair of fcl objects.

    Returns:
        ``{(i, j): (depth, normal)}`` for i < j: depth in metres (the length of the shortest
        translation of one object that separates the pair: fcl's box–box contact depth, or
        EPA for cylinders), normal (3,) unit, pointing from object i to object j. Pairs that
        do not touch are left out.
    """
    request = fcl.CollisionRequest(enable_contact=True, num_max_contacts=8)
    contacts = {}
    for i, j in itertools.combinations(range(len(objects)), 2):
        result = fcl.CollisionResult()
        if fcl.collide(objects[i], objects[j], request, result) and result.contacts:
            deepest = max(result.contacts, key=lambda c: float(c.penetration_depth))
            depth = float(deepest.penetration_depth)
            if depth > 0:
                contacts[(i, j)] = (depth, np.asarray(deepest.normal, dtype=np.float64))
    return contacts


def pair_penetration_depths(scene_one: SceneBatch) -> dict[tuple[int, int], float]:
    """Exact penetration depth (metres) of every penetrating unordered pair of real objects.

    The depth of a pair is the length of the shortest translation of one object that separates
    it from the other (see :func:`pair_contacts`), on the true Box and Cylinder primitives.
    Keys are (i, j), i < j, indices among the real objects in slot order; pairs that do not
    touch are left out.
    """
    objects = [fcl_object(p) for p in primitives(scene_one)]
    return {pair: depth for pair, (depth, _) in pair_contacts(objects).items()}


def fcl_max_penetration(scene_one: SceneBatch) -> float:
    """Deepest exact (Euclidean) pairwise penetration depth in one scene, metres (0 if none).

    Independent of the voxel measure: it checks post-processed poses on the true primitives.
    """
    return max(pair_penetration_depths(scene_one).values(), default=0.0)


# ---------------------------------------------------------------------------------------------
# Minimum-translation separation


@dataclass(frozen=True)
class SeparationResult:
    """What :func:`min_translation_separate` returns; N is the scene's slot count.

    Attributes:
        positions: (N, 3) final positions, metres, world frame; only x and y change.
        quaternions: (N, 4) orientations (x, y, z, w), unchanged.
        iterations: pair resolutions performed.
        separated: whether no pair's planar penetration depth exceeds the tolerance at the end.
        max_depth: deepest planar penetration depth left, metres.
        seconds: wall time, s.
    """

    positions: Tensor
    quaternions: Tensor
    iterations: int
    separated: bool
    max_depth: float
    seconds: float


def planar_prisms(scene_one: SceneBatch) -> list[fcl.CollisionObject]:
    """The real objects as upright fcl prisms: each object's footprint (its yaw only, roll and
    pitch dropped) extruded about z = 0 to a height of 8× the largest horizontal half extent of
    the scene, so that a sideways translation always separates a pair more cheaply than a
    vertical one: their penetration depths and normals are those of the footprints in the
    table plane."""
    parts = primitives(scene_one)
    height = 8.0 * max(float(p.half[:2].max()) for p in parts) if parts else 1.0
    yaws = yaw_from_quaternion(scene_one.quaternions[0, check_one(scene_one)].detach().double())
    prisms = []
    for p, yaw in zip(parts, yaws.tolist(), strict=True):
        upright = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
        half = np.array([p.half[0], p.half[1], height / 2])
        position = np.array([p.position[0], p.position[1], 0.0])
        prisms.append(fcl_object(replace(p, half=half, position=position, quaternion=upright)))
    return prisms


def min_translation_separate(
    scene_one: SceneBatch, tolerance: float = 0.0005, max_iterations: int = 200
) -> SeparationResult:
    """Separate one scene by planar translations only (x, y; yaw, z, roll and pitch unchanged).

    The objects become upright prisms (:func:`planar_prisms`), so that fcl's exact penetration
    depth and contact normal of a pair are the minimum translation that separates the pair's
    footprints in the table plane. Each iteration resolves the deepest pair by moving each of
    its two objects half that depth apart along the normal (projected to the plane and
    normalised): the least total translation that separates this pair, split evenly, since
    neither object is privileged. It stops when no pair is deeper than ``tolerance`` or after
    ``max_iterations`` resolutions (a resolved pair can push an object into a third).

    Args:
        scene_one: one scene (B = 1).
        tolerance: allowed planar penetration depth of a pair, metres (0.5 mm, as MuJoCo's).
        max_iterations: cap on pair resolutions.

    Returns:
        The final poses (padding unchanged), iterations, whether it separated, the depth left
        and the wall time.
    """
    start = time.perf_counter()
    slots = check_one(scene_one)
    prisms = planar_prisms(scene_one)
    xy = scene_one.positions[0, slots, :2].detach().double().numpy().copy()
    iterations = 0
    (i, j), depth, normal = deepest_contact(prisms)
    while depth > tolerance and iterations < max_iterations:
        step = 0.5 * depth * planar_direction(normal, xy[j] - xy[i])
        for k, sign in ((i, -1.0), (j, 1.0)):
            xy[k] += sign * step
            prisms[k].setTranslation(np.array([xy[k, 0], xy[k, 1], 0.0]))
        iterations += 1
        (i, j), depth, normal = deepest_contact(prisms)
    positions = scene_one.positions[0].detach().clone()
    positions[slots, :2] = torch.as_tensor(xy, dtype=positions.dtype)
    quaternions = scene_one.quaternions[0].detach().clone()
    seconds = time.perf_counter() - start
    return SeparationResult(positions, quaternions, iterations, depth <= tolerance, depth, seconds)


def deepest_contact(objects: Sequence[fcl.CollisionObject]) -> tuple[tuple[int, int], float, F64]:
    """The deepest penetrating pair of :func:`pair_contacts`: ((i, j), depth (m), normal (3,)
    from i to j), or ((0, 0), 0.0, 0) when no pair penetrates."""
    contacts = pair_contacts(objects)
    if not contacts:
        return (0, 0), 0.0, np.zeros(3)
    pair = max(contacts, key=lambda key: contacts[key][0])
    return pair, *contacts[pair]


def planar_direction(normal: F64, centres: F64) -> F64:
    """(2,) unit direction in the plane from a contact ``normal`` (3,); the direction of
    ``centres`` (2,) (from one centre to the other) when the normal is (nearly) vertical, x when
    the centres coincide too."""
    for v in (normal[:2], centres):
        norm = float(np.linalg.norm(v))
        if norm > 1e-9:
            result: F64 = v / norm
            return result
    return np.array([1.0, 0.0])
