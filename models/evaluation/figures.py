"""Scenes seen from above: the drawing primitives of every top-down figure, and the thesis's
Figures 4.6 and 4.7 for ``sqpd eval``.

The primitives take plain numpy arrays of one scene's N objects: ``sizes`` (N, 3) superquadric
half-lengths a1, a2, a3 (metres; objects stand upright), ``exponents`` (N, 2) e1, e2,
``positions`` (N, 3) centres (metres) and ``quaternions`` (N, 4) orientations (x, y, z, w).
Every object's footprint is the outline of its superquadric in the table plane. World frame
from above: x right, y up, metres. Everything is drawn on matplotlib's Agg canvas (no display,
no pyplot state).

* :func:`figure_4_6`: the GT path, one row per object count (2, 3, 4): before the push;
  predicted without repulsion; with repulsion; the simulated truth. Each row shows the test
  scene whose prediction without repulsion penetrates the most.
* :func:`figure_4_7`: the R path: a scene the learned segmentation gets right, and one it gets
  wrong (labels spread, the recognised objects overlap before the push), the latter also with
  the "refined", "euclidean" and ground-truth segmentations. Columns: the cloud coloured by
  segment label; the recognised objects; predicted without repulsion; with repulsion; the true
  objects after the push.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from sqpd.client.schema import PUSH_DISTANCE
from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.evaluation.gt_path import load_test_scenes, predict_split
from sqpd.models.evaluation.r_path import CloudScenes, load_cloud_scenes
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.pipeline import GTPipeline, RPipeline, overlapping_before
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import (
    EuclideanSegmenter,
    LabelSegmenter,
    LearnedSegmenter,
    RefinedSegmenter,
    Segmenter,
    matched_iou,
    renumber,
    segment_counts,
)

FloatArray = NDArray[np.float64]

#: Points of each footprint outline.
OUTLINE_POINTS = 96
#: Free border around the objects and the push, metres.
MARGIN = 0.03
#: Object colours, by object (or segment) number.
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
#: Colour of points no segment kept, and of true objects no recognised object matches.
UNMATCHED = "0.55"
#: Resolution of the thesis figures, and the size of one of their panels, inches.
DPI = 100
PANEL_INCHES = 3.4
#: Inches left of the panels (row labels) and above them (the figure's title).
LABEL_INCHES, TITLE_INCHES = 0.9, 0.85
#: A learned segmentation with at least this matched IoU counts as a success in Figure 4.7.
SUCCESS_IOU = 0.9
#: Object counts of Figure 4.6's rows.
FIGURE_4_6_COUNTS = (2, 3, 4)
FIGURE_4_6_TITLES = (
    "before the push",
    "predicted, without repulsion",
    "predicted, with repulsion",
    "simulated truth",
)
FIGURE_4_7_TITLES = (
    "cloud by segment label",
    "recognised objects (before)",
    "predicted, without repulsion",
    "predicted, with repulsion",
    "truth (after the push)",
)


# ----------------------------------------------------------------------- drawing primitives


def colour(index: int) -> str:
    """The colour of object (or segment) ``index``; −1 (none) is grey."""
    return UNMATCHED if index < 0 else COLOURS[index % len(COLOURS)]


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


def footprints(
    sizes: FloatArray, exponents: FloatArray, positions: FloatArray, quaternions: FloatArray
) -> list[FloatArray]:
    """The footprint outline of each of N objects (see :func:`superquadric_outline`).

    Args:
        sizes: (N, 3) half-lengths, metres. exponents: (N, 2) e1, e2.
        positions: (N, 3) centres, metres. quaternions: (N, 4) orientations (x, y, z, w).

    Returns:
        N arrays (:data:`OUTLINE_POINTS` + 1, 2), x and y in metres.
    """
    yaws = yaw_from_quaternions(quaternions)
    return [
        superquadric_outline(sizes[i], exponents[i, 1], positions[i], yaws[i])
        for i in range(len(sizes))
    ]


def draw_objects(
    ax: Axes,
    sizes: FloatArray,
    exponents: FloatArray,
    positions: FloatArray,
    quaternions: FloatArray,
    colours: Sequence[str] | None = None,
) -> None:
    """Draw N objects filled in their colours, each with a tick from its centre along its x axis
    (as long as a1).

    Args:
        ax: the panel.
        sizes, exponents, positions, quaternions: (N, 3), (N, 2), (N, 3), (N, 4) as in
            :func:`footprints` (metres; x, y, z, w).
        colours: N matplotlib colours (default: :func:`colour` of 0 … N−1).
    """
    yaws = yaw_from_quaternions(quaternions)
    outlines = footprints(sizes, exponents, positions, quaternions)
    for i, outline in enumerate(outlines):
        fill = colour(i) if colours is None else colours[i]
        ax.fill(outline[:, 0], outline[:, 1], color=fill, alpha=0.35, linewidth=0)
        ax.plot(outline[:, 0], outline[:, 1], color=fill, linewidth=1.6)
        x, y = positions[i, :2]
        tick = sizes[i, 0]
        ax.plot([x, x + tick * np.cos(yaws[i])], [y, y + tick * np.sin(yaws[i])],
                color=fill, linewidth=1.0)  # fmt: skip


def draw_reference(
    ax: Axes,
    sizes: FloatArray,
    exponents: FloatArray,
    positions: FloatArray,
    quaternions: FloatArray,
    style: str,
) -> None:
    """Draw N objects as thin black outlines in line ``style`` (e.g. "--" truth, ":" before).

    Args:
        ax: the panel.
        sizes, exponents, positions, quaternions: (N, 3), (N, 2), (N, 3), (N, 4) as in
            :func:`footprints` (metres; x, y, z, w).
        style: a matplotlib line style.
    """
    for outline in footprints(sizes, exponents, positions, quaternions):
        ax.plot(outline[:, 0], outline[:, 1], color="black", linewidth=0.9, linestyle=style)


def push_segment(push_start: FloatArray, push_direction: FloatArray) -> FloatArray:
    """(2, 2) x, y (metres) of the pusher's start and end: ``PUSH_DISTANCE`` (0.10 m) along the
    horizontal part of ``push_direction`` (3,) from ``push_start`` (3,)."""
    start = np.asarray(push_start, dtype=np.float64)[:2]
    direction = np.asarray(push_direction, dtype=np.float64)[:2]
    direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
    return np.stack([start, start + PUSH_DISTANCE * direction])


def draw_push(ax: Axes, push_start: FloatArray, push_direction: FloatArray) -> None:
    """Draw the push as an arrow from the pusher's start (a dot), 0.10 m long.

    Args:
        ax: the panel.
        push_start: (3,) the pusher's start, metres.
        push_direction: (3,) the push direction (its horizontal part is drawn).
    """
    (x0, y0), (x1, y1) = push_segment(push_start, push_direction)
    ax.annotate(
        "", xy=(float(x1), float(y1)), xytext=(float(x0), float(y0)),
        arrowprops={"arrowstyle": "-|>", "color": "black", "linewidth": 1.8},
    )  # fmt: skip
    ax.plot([x0], [y0], marker="o", color="black", markersize=4)


def square_limits(
    points: Sequence[FloatArray], margin: float = MARGIN
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Square x and y limits (metres) holding all ``points`` ((k, 2) arrays), with ``margin``."""
    everything = np.concatenate([np.asarray(p, dtype=np.float64)[:, :2] for p in points])
    low, high = everything.min(axis=0) - margin, everything.max(axis=0) + margin
    centre, half = (low + high) / 2.0, float((high - low).max()) / 2.0
    return (float(centre[0] - half), float(centre[0] + half)), (
        float(centre[1] - half),
        float(centre[1] + half),
    )


def style_panel(
    ax: Axes, limits: tuple[tuple[float, float], tuple[float, float]], xlabel: bool = True
) -> None:
    """Square panel at ``limits`` (metres, from :func:`square_limits`), grid, x label."""
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    if xlabel:
        ax.set_xlabel("x (m)")
    ax.grid(alpha=0.3)


class Objects(NamedTuple):
    """One scene's N objects as numpy arrays: sizes (N, 3) and positions (N, 3) in metres,
    exponents (N, 2), quaternions (N, 4) (x, y, z, w). Unpacks into the primitives' arguments."""

    sizes: FloatArray
    exponents: FloatArray
    positions: FloatArray
    quaternions: FloatArray

    @staticmethod
    def of(batch: SceneBatch, scene: int) -> Objects:
        """The real (unmasked) objects of scene ``scene`` of ``batch``."""
        keep = batch.mask[scene]

        def take(t: Tensor) -> FloatArray:
            return np.asarray(t[scene][keep].detach().cpu().double().numpy())

        return Objects(
            take(batch.sizes), take(batch.exponents), take(batch.positions),
            take(batch.quaternions),
        )  # fmt: skip

    def outlines(self) -> list[FloatArray]:
        return footprints(*self)


# ------------------------------------------------------------------------ thesis figures


@dataclass(frozen=True)
class RenderedFigure:
    """A written figure and what the report says of it.

    Attributes:
        path: the PNG file.
        caption: one paragraph for the report.
        scenes: row name → the scene drawn there ("2", "3", "4" objects in Figure 4.6,
            "success" and "failure" in 4.7), numbered among the split's clean pushes with 2 or
            more objects in file order (as
            :func:`~sqpd.models.evaluation.gt_path.load_test_scenes` and
            :func:`~sqpd.models.evaluation.r_path.load_cloud_scenes` load them).
        pixels: (width, height) of the PNG.
    """

    path: Path
    caption: str
    scenes: dict[str, int]
    pixels: tuple[int, int]


def figure_inches(rows: int, columns: int) -> tuple[float, float]:
    """(width, height) inches of a thesis figure of ``rows`` × ``columns`` panels."""
    return (LABEL_INCHES + columns * PANEL_INCHES, TITLE_INCHES + rows * (PANEL_INCHES + 0.35))


def _new_figure(rows: int, columns: int) -> tuple[Figure, NDArray[np.object_]]:
    width, height = figure_inches(rows, columns)
    figure = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(figure)
    axes = np.asarray(figure.subplots(rows, columns, squeeze=False))
    figure.subplots_adjust(
        left=LABEL_INCHES / width, right=0.99, bottom=0.45 / height,
        top=1.0 - TITLE_INCHES / height, wspace=0.25, hspace=0.42,
    )  # fmt: skip
    return figure, axes


def _save(figure: Figure, title: str, path: Path) -> tuple[int, int]:
    """Title ``figure`` (in the band above the panels' own titles) and write it as ``path``;
    returns its (width, height) in pixels."""
    height_inches = float(figure.get_size_inches()[1])
    figure.suptitle(title, fontsize=10, y=1.0 - 0.12 / height_inches, va="top")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png")
    width, height = figure.get_size_inches() * DPI
    return round(float(width)), round(float(height))


def _numpy(t: Tensor) -> FloatArray:
    return np.asarray(t.detach().cpu().double().numpy())


def max_penetration_scenes(
    penetration: Tensor, counts: Tensor, seed: int = 0, object_counts: Sequence[int] = (2, 3, 4)
) -> dict[int, int]:
    """For each object count, the scene whose penetration is the largest.

    Args:
        penetration: (B,) penetration ratio of each scene's prediction, percent.
        counts: (B,) objects per scene.
        seed: breaks ties (e.g. several scenes that do not penetrate at all) in a seeded
            random order.
        object_counts: the counts to choose for; counts without a scene are left out.

    Returns:
        object count → scene index.
    """
    order = torch.randperm(len(penetration), generator=torch.Generator().manual_seed(seed))
    chosen: dict[int, int] = {}
    for count in object_counts:
        candidates = order[counts[order] == count]
        if len(candidates) == 0:
            continue
        values = penetration[candidates]
        chosen[count] = int(candidates[int(torch.argmax(values))])  # first maximum in `order`
    return chosen


def figure_4_6(
    data: str | Path,
    gt_pipeline: GTPipeline,
    out_dir: str | Path,
    seed: int = 0,
    limit: int | None = None,
) -> RenderedFigure:
    """Figure 4.6: GT-path predictions without and with repulsion, one row per object count.

    Runs ``gt_pipeline`` on the test split
    (:func:`~sqpd.models.evaluation.gt_path.load_test_scenes`),
    and for each object count 2, 3, 4 draws the scene whose prediction without repulsion has
    the largest penetration ratio (2 mm voxels, as the tables): where repulsion changes the
    prediction the most. Panels: before the push; predicted without repulsion; with repulsion
    (both with the truth dashed); the simulated truth (the poses before dotted).

    Args:
        data: the dataset folder.
        gt_pipeline: the GT pipeline (dynamics network and repulsion).
        out_dir: folder of ``figure_4_6.png`` (created if missing).
        seed: breaks ties between equally penetrating scenes (:func:`max_penetration_scenes`).
        limit: only the first ``limit`` test scenes with 2 or more objects.

    Raises:
        ValueError: the split has no scene of 2, 3 or 4 objects.
    """
    test = load_test_scenes(data, limit=limit)
    predicted, repulsed = predict_split(gt_pipeline, test)
    penetration = metrics.penetration_ratio(predicted)
    counts = test.object_counts
    chosen = max_penetration_scenes(penetration, counts, seed, FIGURE_4_6_COUNTS)
    if not chosen:
        raise ValueError("figure 4.6: the test split has no scene of 2, 3 or 4 objects")
    figure, axes = _new_figure(len(chosen), len(FIGURE_4_6_TITLES))
    described = []
    for row, (count, b) in enumerate(chosen.items()):
        part = slice(b, b + 1)
        pen_with = float(metrics.penetration_ratio(repulsed.select(part))[0])
        errors = [
            float(metrics.scene_position_error(s.positions[part], test.after.positions[part],
                                               test.after.mask[part])[0])
            for s in (test.before, predicted, repulsed)
        ]  # fmt: skip
        notes = (
            f"no motion: {errors[0]:.1f} cm",
            f"pos. {errors[1]:.1f} cm, pen. {float(penetration[b]):.1f} %",
            f"pos. {errors[2]:.1f} cm, pen. {pen_with:.1f} %",
            f"test scene {b}",
        )
        stages = [Objects.of(s, b) for s in (test.before, predicted, repulsed, test.after)]
        push = (_numpy(test.push_start[b]), _numpy(test.push_direction[b]))
        limits = square_limits([o for s in stages for o in s.outlines()] + [push_segment(*push)])
        for k, (ax, objects, title, note) in enumerate(
            zip(axes[row], stages, FIGURE_4_6_TITLES, notes, strict=True)
        ):
            draw_objects(ax, *objects)
            if k in (1, 2):
                draw_reference(ax, *stages[3], "--")
            elif k == 3:
                draw_reference(ax, *stages[0], ":")
            draw_push(ax, *push)
            ax.set_title(f"{title}\n{note}", fontsize=9)
            style_panel(ax, limits, xlabel=row == len(chosen) - 1)
            ax.tick_params(labelsize=8)
        axes[row][0].set_ylabel(f"{count} objects\ny (m)")
        described.append(
            f"{count} objects: test scene {b} ({int((counts == count).sum())} scenes), "
            f"penetration {float(penetration[b]):.1f} % → {pen_with:.1f} %"
        )
    path = Path(out_dir) / "figure_4_6.png"
    pixels = _save(
        figure,
        "GT path seen from above, per object count the scene repulsion changes the most; "
        f"arrow: the {PUSH_DISTANCE:.2f} m push; dashed: simulated truth; dotted: before",
        path,
    )
    caption = (
        "**Figure 4.6 (layout).** Object pose predictions of the GT path (bundled SQPD-Net "
        "dynamics) and the repulsion module on the simulated test split, one row per object "
        "count: before the push; predicted without repulsion; predicted with repulsion; "
        "simulated truth. Each row is the scene whose prediction without repulsion has the "
        f"largest penetration ratio ({'; '.join(described)}; 2 mm voxels). Seen from above, "
        f"metres; arrow: the {PUSH_DISTANCE:.2f} m push; dashed: the truth after the push; "
        "dotted: the poses before it; titles: position error and penetration ratio. Scenes "
        "are numbered among the test split's clean pushes with 2–4 objects, in file order."
    )
    return RenderedFigure(path, caption, {str(c): b for c, b in chosen.items()}, pixels)


@dataclass(frozen=True)
class _SegmentationSweep:
    """Per scene of the split: the learned segmentation's IoU, count, overlap verdicts."""

    iou: Tensor
    wrong_count: Tensor
    overlap: Tensor


def _sweep_learned(
    scenes: CloudScenes, learned: LearnedSegmenter, r_path: RPipeline, gt: GTPipeline, chunk: int
) -> _SegmentationSweep:
    ious, wrong, overlap = [], [], []
    for k in range(0, scenes.before.num_scenes, chunk):
        part = scenes.select(slice(k, k + chunk))
        mask = torch.ones(part.clouds.shape[:2], dtype=torch.bool)
        counts = part.before.mask.sum(-1)
        labels = learned(part.clouds, mask)
        recognised, _ = r_path.recognize_with_counts(
            part.clouds, TABLE_Z, mask, LabelSegmenter(labels)
        )
        ious.append(matched_iou(labels, part.labels, counts))
        wrong.append(segment_counts(renumber(labels, r_path.min_points)) != counts)
        overlap.append(overlapping_before(recognised))
    return _SegmentationSweep(torch.cat(ious), torch.cat(wrong), torch.cat(overlap))


def choose_segmentation_scenes(
    iou: Tensor, wrong_count: Tensor, overlap: Tensor, counts: Tensor
) -> tuple[int, int]:
    """Figure 4.7's scenes: (success, failure) indices.

    Success: among scenes with the right segment count and no overlap before the push, one
    with a matched IoU of at least :data:`SUCCESS_IOU` and the most objects (then the highest
    IoU); the highest IoU when none reaches it. Failure: among the other scenes whose
    recognised objects overlap before the push, the lowest IoU; the lowest IoU of all when
    none overlaps.

    Args:
        iou: (B,) matched IoU of the learned segmentation. wrong_count: (B,) bool.
        overlap: (B,) bool, the recognised objects overlap before the push. counts: (B,) long.
    """
    scenes = range(len(iou))
    clean = [b for b in scenes if not (bool(wrong_count[b]) or bool(overlap[b]))]

    def success_key(b: int) -> tuple[bool, int, float]:
        reached = float(iou[b]) >= SUCCESS_IOU
        return reached, int(counts[b]) if reached else 0, float(iou[b])

    success = max(clean or scenes, key=success_key)
    others = [b for b in scenes if b != success] or [success]
    failing = [b for b in others if bool(overlap[b])]
    failure = min(failing or others, key=lambda b: float(iou[b]))
    return success, failure


def _matched_colours(recognised: Objects, truth_before: Objects) -> list[str]:
    """Each true object's colour: that of the recognised object matched to it (Hungarian, on
    xy centre distances before the push), grey when none is."""
    colours = [UNMATCHED] * len(truth_before.sizes)
    if len(recognised.sizes) == 0:
        return colours
    cost = np.linalg.norm(
        truth_before.positions[:, None, :2] - recognised.positions[None, :, :2], axis=-1
    )
    for true, slot in zip(*linear_sum_assignment(cost), strict=True):
        colours[int(true)] = colour(int(slot))
    return colours


def _draw_r_row(
    axes: Sequence[Axes],
    scenes: CloudScenes,
    b: int,
    name: str,
    segmenter: Segmenter,
    r_path: RPipeline,
    gt: GTPipeline,
    last: bool,
) -> str:
    """One row of Figure 4.7 (scene ``b``, segmenter ``name``); returns its caption part."""
    part = scenes.select(slice(b, b + 1))
    mask = torch.ones(part.clouds.shape[:2], dtype=torch.bool)
    count = int(part.before.mask.sum())
    labels = renumber(segmenter(part.clouds, mask), r_path.min_points)
    recognised, _ = r_path.recognize_with_counts(part.clouds, TABLE_Z, mask, LabelSegmenter(labels))
    iou = float(matched_iou(labels, part.labels, part.before.mask.sum(-1))[0])
    overlap = bool(overlapping_before(recognised)[0])
    step = gt.predict(recognised, part.push_start, part.push_direction, TABLE_Z)
    assert step.repulsed is not None
    flows, pens = [], []
    for final in (step.predicted, step.repulsed):
        flows.append(float(metrics.flow_error(
            part.before, part.after.positions, part.after.quaternions, recognised,
            final.positions, final.quaternions,
        )[0]))  # fmt: skip
        pens.append(float(metrics.penetration_ratio(final)[0]))
    segments = int(segment_counts(labels)[0])
    rec = Objects.of(recognised, 0)
    truth_before, truth_after = Objects.of(part.before, 0), Objects.of(part.after, 0)
    cloud = _numpy(part.clouds[0])
    point_labels = labels[0].numpy()
    push = (_numpy(part.push_start[0]), _numpy(part.push_direction[0]))
    limits = square_limits(
        [cloud, push_segment(*push), *truth_before.outlines(), *truth_after.outlines()]
    )
    notes = (
        f"{name}: IoU {iou:.2f}, {segments} segments / {count} objects",
        f"{len(rec.sizes)} objects, overlap before: {'yes' if overlap else 'no'}",
        f"flow {flows[0]:.1f} cm, pen. {pens[0]:.1f} %",
        f"flow {flows[1]:.1f} cm, pen. {pens[1]:.1f} %",
        f"test scene {b}",
    )
    ax = axes[0]
    ax.scatter(cloud[:, 0], cloud[:, 1], s=1.5, linewidths=0,
               c=[colour(int(label)) for label in point_labels])  # fmt: skip
    draw_objects(axes[1], *rec)
    draw_reference(axes[1], *truth_before, "--")
    for ax, final in zip(axes[2:4], (step.predicted, step.repulsed), strict=True):
        draw_objects(ax, *Objects.of(final, 0))
        draw_reference(ax, *truth_after, "--")
    draw_objects(axes[4], *truth_after, colours=_matched_colours(rec, truth_before))
    draw_reference(axes[4], *truth_before, ":")
    for ax, title, note in zip(axes, FIGURE_4_7_TITLES, notes, strict=True):
        draw_push(ax, *push)
        ax.set_title(f"{title}\n{note}", fontsize=9)
        style_panel(ax, limits, xlabel=last)
        ax.tick_params(labelsize=8)
    return (
        f"{name} IoU {iou:.2f}, {segments} segments for {count} objects, overlap before "
        f"{'yes' if overlap else 'no'}, flow error {flows[0]:.1f} → {flows[1]:.1f} cm, "
        f"penetration {pens[0]:.1f} → {pens[1]:.1f} %"
    )


def figure_4_7(
    data: str | Path,
    gt_pipeline: GTPipeline,
    segmentation_net: SegmentationNetwork,
    recognition_net: RecognitionNetwork,
    out_dir: str | Path,
    limit: int | None = None,
    chunk: int = 64,
) -> RenderedFigure:
    """Figure 4.7: segmentation, recognition and the R path's prediction, by segmenter.

    Segments every test cloud before the push with the learned segmentation (the thesis's
    R-SQPD-Net), recognises the segments and picks (:func:`choose_segmentation_scenes`) a
    scene it gets right (a) and one where it fails, its recognised objects overlapping before
    the push (b). Rows: (a) learned; (b) learned, refined, euclidean and ground-truth
    segmentation (:mod:`sqpd.models.segmenters`). Columns: the cloud from above coloured by
    segment label (grey: points no kept segment holds); the recognised objects before the
    push (the true ones dashed); predicted without repulsion; with repulsion (the truth after
    the push dashed); the true objects after the push, coloured as the recognised object
    matched to each (the poses before dotted).

    Args:
        data: the dataset folder.
        gt_pipeline: the GT pipeline run on the recognised objects.
        segmentation_net: the segmentation network ("learned" and "refined").
        recognition_net: the recognition network.
        out_dir: folder of ``figure_4_7.png`` (created if missing).
        limit: only the first ``limit`` test scenes with 2 or more objects.
        chunk: clouds segmented at once.
    """
    scenes = load_cloud_scenes(data, limit=limit)
    if scenes.before.num_scenes == 0:
        raise ValueError("figure 4.7: the test split has no scene of 2 or more objects")
    learned = LearnedSegmenter(segmentation_net)
    r_path = RPipeline(learned, recognition_net, gt_pipeline)
    sweep = _sweep_learned(scenes, learned, r_path, gt_pipeline, chunk)
    success, failure = choose_segmentation_scenes(
        sweep.iou, sweep.wrong_count, sweep.overlap, scenes.before.mask.sum(-1)
    )
    rows: list[tuple[str, int, str, Segmenter]] = [
        ("(a)", success, "learned", learned),
        ("(b)", failure, "learned", learned),
        ("(b)", failure, "refined", RefinedSegmenter(learned)),
        ("(b)", failure, "euclidean", EuclideanSegmenter()),
        ("(b)", failure, "ground-truth", LabelSegmenter(scenes.labels[failure : failure + 1])),
    ]
    figure, axes = _new_figure(len(rows), len(FIGURE_4_7_TITLES))
    described = []
    for row, (case, b, name, segmenter) in enumerate(rows):
        text = _draw_r_row(
            axes[row], scenes, b, name, segmenter, r_path, gt_pipeline, row == len(rows) - 1
        )
        axes[row][0].set_ylabel(f"{case} {name}\ny (m)")
        described.append(f"{case} {text}")
    path = Path(out_dir) / "figure_4_7.png"
    pixels = _save(
        figure,
        "R path seen from above: (a) the learned segmentation succeeds, (b) it fails; arrow: "
        f"the {PUSH_DISTANCE:.2f} m push; dashed: true objects; dotted: before the push",
        path,
    )
    overlapping = int(sweep.overlap.sum())
    fails = (
        "where it fails (labels spread over objects, the recognised objects overlap before "
        "the push)"
        if bool(sweep.overlap[failure])
        else "its lowest matched IoU (no other cloud's recognised objects overlap before the push)"
    )
    caption = (
        "**Figure 4.7 (layout).** Point-cloud segmentation, object recognition and the "
        "prediction of the R path. Rows: (a) test scene "
        f"{success}, where the learned segmentation succeeds; (b) test scene {failure}, {fails}, "
        "then the same cloud segmented by `refined`, `euclidean` and the ground-truth labels. "
        "Columns: the cloud from above coloured by segment label (grey: points in no "
        "kept segment); the recognised objects before the push (dashed: the true ones); "
        "predicted without repulsion; with repulsion (dashed: the truth after the push); the "
        "true objects after the push, coloured as the recognised object matched to each "
        f"(dotted: before). Of {scenes.before.num_scenes} test clouds the learned "
        f"segmentation's recognised objects overlap before the push in {overlapping}; "
        f"mean IoU {float(sweep.iou.mean()):.2f}. Rows: {'; '.join(described)}. Scenes are "
        "numbered among the test split's clean pushes with 2–4 objects, in file order."
    )
    return RenderedFigure(path, caption, {"success": success, "failure": failure}, pixels)


def figures_section(
    figures: Sequence[RenderedFigure], report: str | Path
) -> tuple[str, dict[str, Any]]:
    """The report's figures section: Markdown (each figure as an image link relative to the
    report's folder, its caption below) and JSON (links, captions, scenes, pixel sizes)."""
    lines: list[str] = []
    entries: list[dict[str, Any]] = []
    for rendered in figures:
        link = Path(os.path.relpath(rendered.path, Path(report).parent)).as_posix()
        lines += [f"![{rendered.path.stem}]({link})", "", rendered.caption, ""]
        entries.append(
            {"path": link, "caption": rendered.caption, "scenes": rendered.scenes,
             "pixels": list(rendered.pixels)}
        )  # fmt: skip
    return "\n".join(lines).rstrip(), {"figures": entries}
