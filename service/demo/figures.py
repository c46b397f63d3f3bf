"""The PNG of one demo scene: four panels seen from above, one per stage of the push.

Panels, left to right: before the push; predicted without repulsion; predicted with repulsion;
the simulated truth. Every object's footprint is the outline of its (upright) superquadric in the
table plane, filled in the object's colour with a tick from the centre along the object's x axis;
the prediction panels also show the truth as dashed outlines, the truth panel the poses before
the push as dotted ones. The push is an arrow from the pusher's start, as long as the push
(0.10 m). World frame from above: x right, y up, metres. Drawn on matplotlib's Agg canvas (no
display, no pyplot state) with the primitives of :mod:`sqpd.models.evaluation.figures`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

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
#: Figure size, inches, and resolution: 1600 x 460 pixels.
FIGURE_INCHES = (16.0, 4.6)
DPI = 100


def _objects(scene: DemoScene, poses: Poses) -> Objects:
    """The scene's objects at ``poses``."""
    return Objects(scene.sizes, scene.exponents, poses.positions, poses.quaternions)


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
    push = (scene.push_start, scene.push_direction)
    limits = square_limits(
        [o for poses in stages for o in _objects(scene, poses).outlines()] + [push_segment(*push)]
    )
    figure = Figure(figsize=FIGURE_INCHES, dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(stages))
    figure.subplots_adjust(left=0.045, right=0.995, bottom=0.11, top=0.82, wspace=0.22)
    for k, (ax, poses, title, note) in enumerate(
        zip(axes, stages, PANEL_TITLES, notes, strict=True)
    ):
        draw_objects(ax, *_objects(scene, poses))
        if k in (1, 2):
            draw_reference(ax, *_objects(scene, scene.truth), "--")
        elif k == 3:
            draw_reference(ax, *_objects(scene, scene.before), ":")
        draw_push(ax, *push)
        ax.set_title(f"{title}\n{note}" if note else title, fontsize=10)
        style_panel(ax, limits)
    axes[0].set_ylabel("y (m)")
    figure.suptitle(
        f"scene {scene.index}: {scene.num_objects} objects seen from above; arrow: the "
        f"{PUSH_DISTANCE:.2f} m push; dashed: simulated truth; dotted: before the push",
        fontsize=10,
    )
    figure.savefig(path, format="png")
