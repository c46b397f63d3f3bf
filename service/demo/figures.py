"""The PNG of one demo scene: four panels seen from above, one per stage of the push.

Panels, left to right: before the push; predicted without repulsion; predicted with repulsion;
the simulated truth. Every object's footprint is the outline of its (upright) superquadric in the
table plane, filled in the object's colour with a tick from the centre along the object's x axis;
the prediction panels also show the truth as dashed outlines, the truth panel the poses before
the push as dotted ones. The object the push aims at has a star at its centre. The push is an
arrow from the pusher's start, as long as the push (0.10 m). A legend under the panels says all
this and what the notes' abbreviations mean. World frame from above: x right, y up, metres.
Drawn on matplotlib's Agg canvas (no display, no pyplot state) with the primitives of
:mod:`sqpd.models.evaluation.figures`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from sqpd.client.schema import PUSH_DISTANCE
from sqpd.models.evaluation.figures import (
    Objects,
    draw_objects,
    draw_push,
    draw_reference,
    push_segment,
    square_limits,
    style_panel,
)
from sqpd.service.demo.scene import DemoScene, Poses

#: Panel titles, in order.
PANEL_TITLES = (
    "before the push",
    "predicted, without repulsion",
    "predicted, with repulsion",
    "simulated truth",
)
#: Figure size, inches, and resolution: 1600 x 540 pixels.
FIGURE_INCHES = (16.0, 5.4)
DPI = 100
#: The legend's entries, in order, and the line under it.
LEGEND = (
    "object (colour), line: its x axis from the centre",
    "pushed object",
    "push: 0.10 m from the pusher's start",
    "simulated truth (dashed)",
    "before the push (dotted)",
)
ABBREVIATIONS = (
    "pos.: position error, cm;  box yaw: orientation error of the boxes, °;  pen.: penetration "
    "ratio, %: the mean share of an object's volume inside other objects"
)


def _objects(scene: DemoScene, poses: Poses) -> Objects:
    """The scene's objects at ``poses``."""
    return Objects(scene.sizes, scene.exponents, poses.positions, poses.quaternions)


def _mark_pushed(ax: Axes, scene: DemoScene, poses: Poses) -> None:
    x, y = poses.positions[scene.pushed, :2]
    ax.plot([x], [y], marker="*", color="black", markersize=11, linestyle="none")


def _legend(figure: Figure) -> None:
    """The legend under the panels and the line of abbreviations under it."""
    handles = [
        Patch(facecolor="tab:blue", edgecolor="tab:blue", alpha=0.6),
        Line2D([], [], marker="*", color="black", markersize=11, linestyle="none"),
        Line2D([], [], marker=">", color="black", linewidth=1.8, markersize=6),
        Line2D([], [], color="black", linewidth=0.9, linestyle="--"),
        Line2D([], [], color="black", linewidth=0.9, linestyle=":"),
    ]
    figure.legend(handles, LEGEND, loc="lower center", ncols=len(LEGEND), frameon=False,
                  bbox_to_anchor=(0.5, 0.045), fontsize=9)  # fmt: skip
    figure.text(0.5, 0.012, ABBREVIATIONS, ha="center", va="bottom", fontsize=9)


def render_scene(scene: DemoScene, path: Path, notes: Sequence[str] = ("", "", "", "")) -> None:
    """Write the four-panel PNG of a predicted scene (1600 x 540 pixels) to ``path``; see
    :func:`scene_figure`."""
    scene_figure(scene, notes).savefig(path, format="png")


def scene_figure(scene: DemoScene, notes: Sequence[str] = ("", "", "", "")) -> Figure:
    """The four-panel figure of a predicted scene, with its legend (on an Agg canvas).

    Args:
        scene: a scene with its prediction (``predicted`` and ``repulsed`` set).
        notes: one line per panel under its title (e.g. the panel's errors).

    Raises:
        ValueError: the scene has no prediction, or ``notes`` is not four lines.
    """
    if scene.predicted is None or scene.repulsed is None:
        raise ValueError(f"scene {scene.index} has no prediction to draw")
    if len(notes) != len(PANEL_TITLES):
        raise ValueError(f"notes must hold {len(PANEL_TITLES)} lines, got {len(notes)}")
    stages = (scene.before, scene.predicted, scene.repulsed, scene.truth)
    push = (scene.push_start, scene.push_direction)
    limits = square_limits(
        [o for poses in stages for o in _objects(scene, poses).outlines()] + [push_segment(*push)]
    )
    figure = Figure(figsize=FIGURE_INCHES, dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(stages))
    figure.subplots_adjust(left=0.045, right=0.995, bottom=0.2, top=0.84, wspace=0.22)
    for k, (ax, poses, title, note) in enumerate(
        zip(axes, stages, PANEL_TITLES, notes, strict=True)
    ):
        draw_objects(ax, *_objects(scene, poses))
        if k in (1, 2):
            draw_reference(ax, *_objects(scene, scene.truth), "--")
        elif k == 3:
            draw_reference(ax, *_objects(scene, scene.before), ":")
        _mark_pushed(ax, scene, poses)
        draw_push(ax, *push)
        ax.set_title(f"{title}\n{note}" if note else title, fontsize=10)
        style_panel(ax, limits)
    axes[0].set_ylabel("y (m)")
    figure.suptitle(
        f"scene {scene.index}: {scene.num_objects} objects seen from above, pushed "
        f"{PUSH_DISTANCE:.2f} m (MuJoCo)",
        fontsize=10,
    )
    _legend(figure)
    return figure
