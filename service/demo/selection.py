"""The pushes ``sqpd demo`` shows: seeded MuJoCo pushes, chosen so that most of them make the
pushed object meet a neighbour (the case repulsion is for).

A push *meets a neighbour* when the footprint of the object it aims at, slid along the push
direction, overlaps another object's footprint within :data:`REACH` of travel (the pushed
object travels 3–9 cm: the pusher starts 1–7 cm from it and moves 10 cm). For each demo scene
the simulator draws up to :data:`CANDIDATES` candidate pushes from the seed's stream and the
first that meets a neighbour is kept, else the first clean one; pushes whose outcome is not OK
(an object tipped, fell, left the workspace) are never kept. Everything follows from the seed.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.path import Path as Region

from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.models.evaluation.figures import footprints
from sqpd.service.demo.scene import DemoScene, scene_from_record

#: Split code of the demo's scene seeds (apart from the dataset's train/val/test codes).
DEMO_SPLIT = 9
#: Candidate pushes drawn for each demo scene, at most (more while none is clean).
CANDIDATES = 32
#: How far the pushed object may slide before meeting a neighbour, m.
REACH = 0.03
#: The sliding step of :func:`contact_travel`, m.
STEP = 0.002


def contact_travel(scene: DemoScene) -> float:
    """How far the pushed object's footprint slides along the push, before the push, until it
    overlaps another object's: metres (a multiple of :data:`STEP`), ``inf`` beyond
    :data:`REACH`."""
    before = scene.before
    outlines = footprints(scene.sizes, scene.exponents, before.positions, before.quaternions)
    pushed = outlines[scene.pushed]
    others = [Region(o) for k, o in enumerate(outlines) if k != scene.pushed]
    for travel in np.arange(0.0, REACH + STEP / 2, STEP):
        slid = pushed + travel * scene.push_direction[:2]
        region = Region(slid)
        for other in others:
            if region.contains_points(other.vertices).any() or other.contains_points(slid).any():
                return float(travel)
    return math.inf


def meets_neighbour(scene: DemoScene) -> bool:
    """Whether the pushed object meets another object within :data:`REACH` of travel."""
    return contact_travel(scene) <= REACH


def simulate_scenes(count: int, seed: int) -> list[DemoScene]:
    """``count`` clean single pushes of 2, 3, 4, 2, ... objects ("unknown" sizes), each the
    first of up to :data:`CANDIDATES` seeded candidates that meets a neighbour (else the first
    clean one); numbered 0 … count − 1."""
    scenes: list[DemoScene] = []
    index = 0  # the simulator's scene index: the candidates' seeds, in order
    while len(scenes) < count:
        config = SceneConfig(n_objects=2 + len(scenes) % 3, size_set="unknown")
        chosen: DemoScene | None = None
        for drawn in range(10 * CANDIDATES):
            if drawn >= CANDIDATES and chosen is not None:
                break
            record = simulate_scene(config, seed, DEMO_SPLIT, index)[0]
            index += 1
            if int(record["status"]) != 0:
                continue
            candidate = scene_from_record(record, len(scenes))
            if meets_neighbour(candidate):
                chosen = candidate
                break
            if chosen is None:
                chosen = candidate
        if chosen is None:
            raise RuntimeError(f"no clean push among {10 * CANDIDATES} candidates (seed {seed})")
        scenes.append(chosen)
    return scenes


__all__ = ["CANDIDATES", "DEMO_SPLIT", "REACH", "contact_travel", "meets_neighbour",
           "simulate_scenes"]  # fmt: skip
