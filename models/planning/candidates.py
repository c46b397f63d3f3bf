"""Candidate pushes of the planner, as the official SQPD-Net sampler draws them.

A push is four discrete choices: the object pushed, one of 8 world directions k·π/4, a height
level and a start offset. It aims through the object's centre; the pusher's tip starts
``ceil(100·min(a1, a2))/100 + 0.03 + offset`` metres before the centre (offset one of
:data:`START_OFFSETS`) and travels the trained 0.10 m. The tip's height is
``table_z + TIP_ABOVE_TABLE + level·HEIGHT_STEP`` with the levels kept 2 cm below the object's
top, at most :data:`MAX_LEVEL` (the official controller's cap "to prevent fall-over"), and
low enough not to tip a narrow object over (:data:`TOPPLE_FRICTION`).

The choices are drawn before the rollout; the start positions are computed from the poses of
each step (a sequence's later pushes aim at where its objects are predicted to be). Units:
metres, radians, world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.scene import SceneBatch

#: World push directions: k·π/4, k = 0..7.
DIRECTIONS = 8
#: Extra start distances, metres (official: 0.02·U{0..3}).
START_OFFSETS = (0.0, 0.02, 0.04, 0.06)
#: Start distance beyond the rounded-up smaller half-length, metres (official planner: 3 cm).
START_CLEARANCE = 0.03
#: Height of the lowest tip centre above the table, metres: the simulator's pusher radius
#: (6 mm) plus 2 mm, as the training pushes (``sqpd.client.sim.task.sample_push``).
TIP_ABOVE_TABLE = 0.008
#: Vertical distance between push levels, metres (0.192 / 4, as the official generator).
HEIGHT_STEP = 0.048
#: Highest level the planner uses (the official controller caps it at 1).
MAX_LEVEL = 1
#: How far below an object's top the pusher's tip stays at least, metres.
TOP_MARGIN = 0.02
#: The highest object–table friction coefficient the planner allows for (the simulator draws
#: 0.3–0.5). Pushed at height h, an upright object tips over an edge of its footprint before it
#: slides once h > (the edge's distance from the centre) / friction; a pushed box turns, so the
#: edge can be its nearest one: the tip stays at most min(a1, a2) / friction above the table.
#: The dynamics never saw a tipping push (tipped pushes are not in the training data), and a
#: tipped cylinder rolls off the table. Without this cap, level-1 pushes (5.6 cm) tipped planks
#: and 4.8 cm wide cylinders in the closed-loop singulation of 5 objects.
TOPPLE_FRICTION = 0.5


@dataclass(frozen=True)
class PushChoices:
    """The discrete choices of S sequences of H pushes each.

    Attributes:
        target: (S, H) long, the object slot pushed.
        direction: (S, H) long, direction index k (angle k·π/4).
        level: (S, H) long, height level in 0..MAX_LEVEL (lowered to the object's highest
            allowed level when the push is built).
        offset: (S, H) long, index into :data:`START_OFFSETS`.
    """

    target: Tensor
    direction: Tensor
    level: Tensor
    offset: Tensor

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.target.shape[0]), int(self.target.shape[1])

    def select(self, index: Tensor) -> PushChoices:
        """The sequences ``index`` ((K,) long) of these choices."""
        return PushChoices(
            self.target[index], self.direction[index], self.level[index], self.offset[index]
        )

    @staticmethod
    def cat(parts: list[PushChoices]) -> PushChoices:
        """The sequences of ``parts`` in order (all of one horizon)."""
        return PushChoices(
            torch.cat([p.target for p in parts]),
            torch.cat([p.direction for p in parts]),
            torch.cat([p.level for p in parts]),
            torch.cat([p.offset for p in parts]),
        )


def uniform_choices(
    counts: int, sequences: int, horizon: int, generator: torch.Generator
) -> PushChoices:
    """S = ``sequences`` sequences of H = ``horizon`` pushes drawn uniformly (objects among the
    first ``counts`` slots), from ``generator`` (reproducible)."""
    shape = (sequences, horizon)
    return PushChoices(
        torch.randint(counts, shape, generator=generator),
        torch.randint(DIRECTIONS, shape, generator=generator),
        torch.randint(MAX_LEVEL + 1, shape, generator=generator),
        torch.randint(len(START_OFFSETS), shape, generator=generator),
    )


def direction_vectors(direction: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """(..., 3) unit world directions (cos, sin, 0) of direction indices (...) long."""
    angle = direction.to(dtype) * (torch.pi / 4)
    return torch.stack([torch.cos(angle), torch.sin(angle), torch.zeros_like(angle)], dim=-1)


def allowed_levels(scene: SceneBatch, table_z: float) -> Tensor:
    """(B, N) long: the highest level whose tip stays :data:`TOP_MARGIN` below each object's
    top (upright objects: top = centre z + a3) and at most min(a1, a2) /
    :data:`TOPPLE_FRICTION` above the table, at most :data:`MAX_LEVEL`, at least 0."""
    top = scene.positions[..., 2] + scene.sizes[..., 2]
    below_top = top - TOP_MARGIN
    below_topple = table_z + scene.sizes[..., :2].amin(-1) / TOPPLE_FRICTION
    room = (torch.minimum(below_top, below_topple) - (table_z + TIP_ABOVE_TABLE)).clamp(min=0.0)
    return torch.floor(room / HEIGHT_STEP + 1e-6).long().clamp(max=MAX_LEVEL)


def push_starts(
    scene: SceneBatch,
    target: Tensor,
    direction: Tensor,
    level: Tensor,
    offset: Tensor,
    table_z: float,
) -> tuple[Tensor, Tensor]:
    """The pushes of one step of S sequences.

    Args:
        scene: S scenes (each sequence's objects at this step's poses).
        target, direction, level, offset: (S,) long choices of this step.
        table_z: the table top's height, metres.

    Returns:
        (S, 3) tip start positions and (S, 3) unit directions, metres, world frame.
    """
    rows = torch.arange(scene.num_scenes)
    centre = scene.positions[rows, target]
    half = scene.sizes[rows, target, :2].amin(-1)
    extra = torch.tensor(START_OFFSETS, dtype=scene.dtype)[offset]
    distance = torch.ceil(100.0 * half - 1e-6) / 100.0 + START_CLEARANCE + extra
    unit = direction_vectors(direction, scene.dtype)
    start = centre - distance[:, None] * unit
    chosen = torch.minimum(level, allowed_levels(scene, table_z)[rows, target])
    start[:, 2] = table_z + TIP_ABOVE_TABLE + chosen.to(scene.dtype) * HEIGHT_STEP
    return start, unit


def built_levels(starts: Tensor, table_z: float) -> Tensor:
    """(...) long: the height level of pushes whose tips start at ``starts`` (..., 3)."""
    return torch.round((starts[..., 2] - table_z - TIP_ABOVE_TABLE) / HEIGHT_STEP).long()
