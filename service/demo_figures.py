"""The PNG of one demo scene: four panels seen from above, one per stage of the push.

Panels, left to right: before the push; predicted without repulsion; predicted with repulsion;
the simulated truth. Every object's footprint is the outline of its (upright) superquadric in the
table plane, filled in the object's colour with a tick from the centre along the object's x axis;
the prediction panels also show the truth as dashed outlines, the truth panel the poses before
the push as dotted ones. The push is an arrow from the pusher's start, as long as the push
(0.10 m). World frame from above: x right, y up, metres. Drawn on matplotlib's Agg canvas (no
display, no pyplot state).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from sqpd.client.schema import PUSH_DISTANCE
from sqpd.service.demo_scene import DemoScene, Poses

#: Points of each footprint outline.
OUTLINE_POINTS = 96
#: Panel titles, in order.
PANEL_TITLES = (
    "before the push",
    "predicted, without repulsion",
    "predicted, with repulsion",
    "simulated truth",
)
#: Figure size, inches, and resolution: 1600 x 460 pixels.
FIGURE_INCHES = (16.0, 4.6)
DPI = 100
#: Free border around the objects and the push, metres.
MARGIN = 0.03
_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def yaw_from_quaternions(quaternions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Yaw about world z, radians, of quaternions (..., 4) (x, y, z, w)."""
    x, y, z, w = np.moveaxis(np.asarray(quaternions, dtype=np.float64), -1, 0)
    return np.asarray(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _signed_power(value: NDArray[np.float64], exponent: float) -> NDArray[np.float64]:
    return np.sign(value) * np.abs(value) ** exponent


def superquadric_outline(
    half_lengths: Sequence[float],
    e2: float,
    centre: Sequence[float],
    yaw: float,
    points: int = OUTLINE_POINTS,
) -> NDArray[np.float64]:
    """The footprint of an upright superquadric in the table plane, as a closed polygon.

    In the object's frame the footprint is ``|x/a1|^(2/e2) + |y/a2|^(2/e2) = 1``, traced by
    ``x = a1 sgn(cos t)|cos t|^e2``, ``y = a2 sgn(sin t)|sin t|^e2`` for t in [0, 2π); it is
    turned by ``yaw`` about z and moved to ``centre``.

    Args:
        half_lengths: a1, a2 (a3 is ignored), metres.
        e2: the horizontal exponent (0.2 about a box, 1.0 an ellipse).
        centre: x, y (z ignored) of the object's centre, metres.
        yaw: rotation about world z, radians.
        points: vertices of the polygon.

    Returns:
        (points + 1, 2) x, y in metres; the last vertex repeats the first.
    """
    t = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    local = np.stack(
        [half_lengths[0] * _signed_power(np.cos(t), e2),
         half_lengths[1] * _signed_power(np.sin(t), e2)],
        axis=1,
    )  # fmt: skip
    c, s = np.cos(yaw), np.sin(yaw)
    world = local @ np.array([[c, s], [-s, c]]) + np.asarray(centre[:2], dtype=np.float64)
    return np.concatenate([world, world[:1]])


def _outlines(scene: DemoScene, poses: Poses) -> list[NDArray[np.float64]]:
    yaws = yaw_from_quaternions(poses.quaternions)
    return [
        superquadric_outline(scene.sizes[i], scene.exponents[i, 1], poses.positions[i], yaws[i])
        for i in range(scene.num_objects)
    ]


def _draw_objects(ax: Axes, scene: DemoScene, poses: Poses) -> None:
    yaws = yaw_from_quaternions(poses.quaternions)
    for i, outline in enumerate(_outlines(scene, poses)):
        colour = _COLOURS[i % len(_COLOURS)]
        ax.fill(outline[:, 0], outline[:, 1], color=colour, alpha=0.35, linewidth=0)
        ax.plot(outline[:, 0], outline[:, 1], color=colour, linewidth=1.6)
        x, y = poses.positions[i, :2]
        tick = scene.sizes[i, 0]
        ax.plot([x, x + tick * np.cos(yaws[i])], [y, y + tick * np.sin(yaws[i])],
                color=colour, linewidth=1.0)  # fmt: skip


def _draw_reference(ax: Axes, scene: DemoScene, poses: Poses, style: str) -> None:
    for outline in _outlines(scene, poses):
        ax.plot(outline[:, 0], outline[:, 1], color="black", linewidth=0.9, linestyle=style)


def _push_end(scene: DemoScene) -> NDArray[np.float64]:
    return scene.push_start[:2] + PUSH_DISTANCE * scene.push_direction[:2]


def _draw_push(ax: Axes, scene: DemoScene) -> None:
    start, end = scene.push_start[:2], _push_end(scene)
    ax.annotate(
        "", xy=(float(end[0]), float(end[1])), xytext=(float(start[0]), float(start[1])),
        arrowprops={"arrowstyle": "-|>", "color": "black", "linewidth": 1.8},
    )  # fmt: skip
    ax.plot([start[0]], [start[1]], marker="o", color="black", markersize=4)


def _limits(scene: DemoScene, stages: Sequence[Poses]) -> tuple[tuple[float, float], ...]:
    """Square x and y limits holding every outline and the push, with :data:`MARGIN`."""
    everything = np.concatenate(
        [o for poses in stages for o in _outlines(scene, poses)]
        + [np.stack([scene.push_start[:2], _push_end(scene)])]
    )
    low, high = everything.min(axis=0) - MARGIN, everything.max(axis=0) + MARGIN
    centre, half = (low + high) / 2.0, float((high - low).max()) / 2.0
    return tuple((float(c - half), float(c + half)) for c in centre)


def render_scene(scene: DemoScene, path: Path, notes: Sequence[str] = ("", "", "", "")) -> None:
    """Write the four-panel PNG of a predicted scene (1600 x 460 pixels) to ``path``.

    Args:
        scene: a scene with its prediction (``predicted`` and ``repulsed`` set).
        path: the PNG file.
        notes: one line per panel under its title (e.g. the panel's errors).

    Raises:
        ValueError: the scene has no prediction, or ``notes`` is not four lines.
    """
    if scene.predicted is None or scene.repulsed is None:
        raise ValueError(f"scene {scene.index} has no prediction to draw")
    if len(notes) != len(PANEL_TITLES):
        raise ValueError(f"notes must hold {len(PANEL_TITLES)} lines, got {len(notes)}")
    stages = (scene.before, scene.predicted, scene.repulsed, scene.truth)
    xlim, ylim = _limits(scene, stages)
    figure = Figure(figsize=FIGURE_INCHES, dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(stages))
    figure.subplots_adjust(left=0.045, right=0.995, bottom=0.11, top=0.82, wspace=0.22)
    for k, (ax, poses, title, note) in enumerate(
        zip(axes, stages, PANEL_TITLES, notes, strict=True)
    ):
        _draw_objects(ax, scene, poses)
        if k in (1, 2):
            _draw_reference(ax, scene, scene.truth, "--")
        elif k == 3:
            _draw_reference(ax, scene, scene.before, ":")
        _draw_push(ax, scene)
        ax.set_title(f"{title}\n{note}" if note else title, fontsize=10)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y (m)")
    figure.suptitle(
        f"scene {scene.index}: {scene.num_objects} objects seen from above; arrow: the "
        f"{PUSH_DISTANCE:.2f} m push; dashed: simulated truth; dotted: before the push",
        fontsize=10,
    )
    figure.savefig(path, format="png")
