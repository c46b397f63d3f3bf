"""The R path on the test split (Tables 4.2 and 4.3), one block per segmenter.

For each segmenter (:mod:`sqpd.models.segmenters`; "ground-truth" uses the dataset's labels,
Table 4.3) the scene clouds before the push are segmented, each segment recognised as an
upright superquadric, and the push predicted without and with repulsion. Per scene:

* segmentation: mean IoU after Hungarian matching, whether the number of segments is wrong;
* whether the recognised objects already overlap before the push
  (:func:`~sqpd.models.pipeline.overlapping_before`);
* flow error (cm, §4.2.2) and penetration ratio (%, 2 mm voxels), without and with repulsion.

All by object count 2 / 3 / 4 / Total, as in the thesis.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.data import SCENE_FIELDS
from sqpd.models.evaluation.gt_path import TestScenes, multi_object_arrays, scored_scenes
from sqpd.models.evaluation.tables import (
    MetricTable,
    aggregate_by_object_count,
    to_json,
    to_markdown,
)
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.pipeline import GTPipeline, RPipeline, overlapping_before
from sqpd.models.segmenters import (
    LabelSegmenter,
    LearnedSegmenter,
    RefinedSegmenter,
    Segmenter,
    make_segmenter,
    matched_iou,
    segment_counts,
)

GROUND_TRUTH = "ground-truth"

R_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mean_iou", "Mean IoU"),
    ("wrong_count", "Wrong count (%)"),
    ("overlap_before", "Overlap before (%)"),
    ("flow_error", "Flow error (cm)"),
    ("penetration_ratio", "Penetration ratio (%)"),
)


@dataclass(frozen=True)
class CloudScenes(TestScenes):
    """Test scenes with their clouds before the push: (B, P, 3) points, metres, and (B, P)
    labels (object i, −1 for none)."""

    clouds: Tensor
    labels: Tensor

    def select(self, part: slice) -> CloudScenes:
        return CloudScenes(
            self.before.select(part),
            self.after.select(part),
            self.push_start[part],
            self.push_direction[part],
            self.clouds[part],
            self.labels[part],
        )


def load_cloud_scenes(
    data: str | Path, split: str = "test", limit: int | None = None
) -> CloudScenes:
    """Clean pushes of ``split`` with 2 or more objects, with their before-push clouds."""
    fields = (*SCENE_FIELDS, "cloud_before", "labels_before")
    arrays = multi_object_arrays(data, split, fields, limit)
    scenes = scored_scenes(arrays)
    # Stored labels: 0 = table (removed from these clouds), i + 1 = object i.
    return CloudScenes(
        scenes.before, scenes.after, scenes.push_start, scenes.push_direction,
        arrays["cloud_before"].float(), arrays["labels_before"].long() - 1,
    )  # fmt: skip


def _scene_rows(
    scenes: CloudScenes, segmenter: Segmenter, recognition: RecognitionNetwork, gt: GTPipeline
) -> dict[str, dict[str, Tensor]]:
    """Per-scene values of one segmenter on a chunk: {"w/o": {...}, "with": {...}}."""
    mask = torch.ones(scenes.clouds.shape[:2], dtype=torch.bool)
    labels = segmenter(scenes.clouds, mask)
    # The labels are reused (the network runs once per cloud, not again inside the pipeline).
    r_path = RPipeline(LabelSegmenter(labels, segmenter.name), recognition, gt)
    recognised = r_path.recognize(scenes.clouds, TABLE_Z)
    counts = scenes.before.mask.sum(-1)
    common = {
        "mean_iou": matched_iou(labels, scenes.labels, counts),
        "wrong_count": 100.0 * (segment_counts(labels) != counts).double(),
        "overlap_before": 100.0 * overlapping_before(recognised).double(),
    }
    step = gt.predict(recognised, scenes.push_start, scenes.push_direction, TABLE_Z)
    assert step.repulsed is not None
    rows = {}
    for mode, final in (("w/o", step.predicted), ("with", step.repulsed)):
        flow = metrics.flow_error(
            scenes.before,
            scenes.after.positions,
            scenes.after.quaternions,
            recognised,
            final.positions,
            final.quaternions,
        )
        rows[mode] = common | {
            "flow_error": flow,
            "penetration_ratio": metrics.penetration_ratio(final),
        }
    return rows


def evaluate_r_path(
    data: str | Path,
    gt: GTPipeline,
    segmentation: SegmentationNetwork | None,
    recognition: RecognitionNetwork,
    segmenters: tuple[str, ...] = (GROUND_TRUTH, "learned", "refined", "euclidean"),
    limit: int | None = None,
    chunk: int = 64,
) -> dict[str, Any]:
    """The R-path tables; returns Markdown, JSON, per-segmenter seconds and the scene count."""
    scenes = load_cloud_scenes(data, limit=limit)
    per_scene: dict[str, list[dict[str, dict[str, Tensor]]]] = {name: [] for name in segmenters}
    seconds = dict.fromkeys(segmenters, 0.0)
    for k in range(0, scenes.before.num_scenes, chunk):
        part = scenes.select(slice(k, k + chunk))
        mask = torch.ones(part.clouds.shape[:2], dtype=torch.bool)
        learned_labels: Tensor | None = None
        for name in segmenters:
            start = time.perf_counter()
            segmenter: Segmenter
            if name == GROUND_TRUTH:
                segmenter = LabelSegmenter(part.labels)
            elif name in ("learned", "refined") and segmentation is not None:
                if learned_labels is None:
                    learned_labels = LearnedSegmenter(segmentation)(part.clouds, mask)
                cached = LabelSegmenter(learned_labels, "learned")
                segmenter = cached if name == "learned" else RefinedSegmenter(cached)
            else:
                segmenter = make_segmenter(name, segmentation)
            per_scene[name].append(_scene_rows(part, segmenter, recognition, gt))
            seconds[name] += time.perf_counter() - start
    counts = scenes.before.mask.sum(-1)
    tables, methods = [], []
    for name in segmenters:
        for mode in ("w/o", "with"):
            values = {
                key: torch.cat([c[mode][key] for c in per_scene[name]]) for key, _ in R_COLUMNS
            }
            tables.append(aggregate_by_object_count(values, counts))
            methods.append(f"{name} {mode} repulsion")
    return {
        "markdown": to_markdown(tables, methods, columns=R_COLUMNS),
        "json": {"rows": _json_rows(tables, methods)},
        "scenes": int(scenes.before.num_scenes),
        "seconds": seconds,
    }


def _json_rows(tables: list[MetricTable], methods: list[str]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = json.loads(to_json(tables, methods))["rows"]
    return rows
