"""Segmentation alone, on clouds where objects touch: ``sqpd eval --sections segmentation``.

For each dataset (a name, a folder, a split and whether the clouds are those before or after
the push) and each segmenter (:mod:`sqpd.models.segmenters`; "ground-truth" = the dataset's
labels), every cloud is segmented, the segments recognised as upright superquadrics
(:class:`~sqpd.models.pipeline.RPipeline`), and per scene:

* mean IoU after Hungarian matching of segments to the true objects;
* whether the number of segments is wrong (and whether too few: objects merged);
* each true object's recognised-centre error: the horizontal distance (cm) between the true
  centre and the centre recognised from its matched segment; an object no segment is matched
  to counts as an infinite error (so the p50 is honest about misses).

A true object is one with at least ``min_points`` (the pipeline's 50) points in the 2048-point
cloud: after a push an object can hide behind another, and no segmenter can find it then; the
points of such hidden objects are left out of the IoU. Rows by object count; the centre error
is the median over the row's objects.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.data import load_split_arrays
from sqpd.models.evaluation.tables import (
    CountGroup,
    MetricRow,
    MetricTable,
    aggregate_by_object_count,
    to_json,
    to_markdown,
)
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork, match_labels
from sqpd.models.pipeline import RPipeline
from sqpd.models.segmenters import LabelSegmenter, Segmenter, make_segmenter, segment_counts

GROUND_TRUTH = "ground-truth"
#: Rows of the segmentation tables.
SEGMENTATION_COUNTS: tuple[CountGroup, ...] = (1, 2, 3, 4, 5, 6)
SEGMENTATION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mean_iou", "Mean IoU"),
    ("wrong_count", "Wrong count (%)"),
    ("merged", "Too few (%)"),
    ("centre_p50", "Centre error p50 (cm)"),
    ("milliseconds", "ms / cloud"),
)


@dataclass(frozen=True)
class SegmentationClouds:
    """Clouds of one dataset with their truth.

    Attributes:
        clouds: (B, P, 3) float32 points, metres, table removed.
        labels: (B, P) long, 0 … counts[b] − 1 for the true objects' points, −1 for the others.
        counts: (B,) long, true objects per cloud (see the module docstring).
        centres: (B, O, 2) float64, the true objects' horizontal centres, metres, object k of
            ``labels`` in row k (padding beyond counts[b]).
    """

    clouds: Tensor
    labels: Tensor
    counts: Tensor
    centres: Tensor


def load_segmentation_clouds(
    data: str | Path, split: str, when: str, limit: int | None = None, min_points: int = 50
) -> SegmentationClouds:
    """The clean records of ``split`` as :class:`SegmentationClouds` of their cloud ``when``
    ("before" or "after" the push), the first ``limit`` records with a non-empty cloud."""
    if when not in ("before", "after"):
        raise ValueError(f"when must be 'before' or 'after', got {when!r}")
    fields = (f"cloud_{when}", f"labels_{when}", f"positions_{when}", f"cloud_raw_count_{when}")
    arrays = load_split_arrays(data, split, fields)
    seen = arrays[f"cloud_raw_count_{when}"] > 0
    clouds = arrays[f"cloud_{when}"][seen][:limit].float()
    stored = arrays[f"labels_{when}"][seen][:limit].long() - 1  # stored: i + 1 = object i
    positions = arrays[f"positions_{when}"][seen][:limit].double()
    labels = torch.full_like(stored, -1)
    centres = torch.zeros(len(clouds), positions.shape[1], 2, dtype=torch.float64)
    counts = torch.zeros(len(clouds), dtype=torch.long)
    for b in range(len(clouds)):
        objects, points = torch.unique(stored[b][stored[b] >= 0], return_counts=True)
        for k, obj in enumerate(objects[points >= min_points].tolist()):
            labels[b][stored[b] == obj] = k
            centres[b, k] = positions[b, obj, :2]
            counts[b] = k + 1
    return SegmentationClouds(clouds, labels, counts, centres)


def score_labels(
    data: SegmentationClouds, labels: Tensor, recognition: RecognitionNetwork
) -> dict[str, Tensor]:
    """Per-scene IoU, wrong and too-few counts (%), and (B, O) centre errors (cm; inf for an
    object no segment is matched to, NaN for padding) of ``labels`` (B, P) on ``data``."""
    counts = data.counts
    slots = max(int(labels.max()) + 1, int(counts.max()), 1)
    one_hot = torch.nn.functional.one_hot(labels.clamp_min(0), slots) * (labels >= 0)[..., None]
    match = match_labels(one_hot.float(), data.labels, counts, hard=False)
    recognised = RPipeline(LabelSegmenter(labels), recognition, None).recognize(
        data.clouds, TABLE_Z
    )
    o = data.centres.shape[1]
    errors = torch.full((len(counts), o), math.nan, dtype=torch.float64)
    for b in range(len(counts)):
        for k in range(int(counts[b])):
            segment = int(match.permutation[b, k])
            hit = segment < recognised.max_objects and bool(recognised.mask[b, segment])
            if hit and float(match.iou[b, k]) > 0:
                offset = recognised.positions[b, segment, :2] - data.centres[b, k]
                errors[b, k] = 100.0 * float(offset.norm())
            else:
                errors[b, k] = math.inf
    found = segment_counts(labels)
    return {
        "mean_iou": match.mean_iou.double(),
        "wrong_count": 100.0 * (found != counts).double(),
        "merged": 100.0 * (found < counts).double(),
        "centre_errors": errors,
    }


def _with_centre_p50(table: MetricTable, errors: Tensor, counts: Tensor) -> MetricTable:
    """``table`` with each row's ``centre_p50``: the median over the row's objects."""
    rows = []
    for row in table.rows:
        if row.label == "Total":
            members = torch.ones_like(counts, dtype=torch.bool)
            members &= torch.isin(counts, torch.tensor(_all_counts(table), dtype=counts.dtype))
        else:
            low, _, high = row.label.partition("–")
            members = (counts >= int(low)) & (counts <= int(high or low))
        values = errors[members].flatten()
        values = values[~torch.isnan(values)]
        p50 = float(values.quantile(0.5, interpolation="lower")) if len(values) else math.nan
        rows.append(
            MetricRow(row.label, row.scenes, row.values | {"centre_p50": p50},
                      row.defined | {"centre_p50": len(values)})
        )  # fmt: skip
    return replace(table, rows=tuple(rows), metrics=(*table.metrics, "centre_p50"))


def _all_counts(table: MetricTable) -> list[int]:
    out: list[int] = []
    for row in table.rows[:-1]:
        low, _, high = row.label.partition("–")
        out.extend(range(int(low), int(high or low) + 1))
    return out


def _segmenter(name: str, labels: Tensor, network: SegmentationNetwork | None) -> Segmenter:
    return LabelSegmenter(labels) if name == GROUND_TRUTH else make_segmenter(name, network)


def evaluate_segmentation(
    datasets: Sequence[tuple[str, str | Path, str, str]],
    recognition: RecognitionNetwork,
    network: SegmentationNetwork | None,
    segmenters: Sequence[str],
    limit: int | None = None,
    chunk: int = 64,
) -> dict[str, Any]:
    """One table per dataset (``(title, folder, split, "before" | "after")``), one block of
    rows per segmenter; returns Markdown, JSON and the clouds per dataset."""
    markdown, data_json, clouds = [], {}, {}
    for title, folder, split, when in datasets:
        data = load_segmentation_clouds(folder, split, when, limit)
        clouds[title] = len(data.counts)
        tables = []
        for name in segmenters:
            parts: list[dict[str, Tensor]] = []
            seconds = 0.0
            for k in range(0, len(data.counts), chunk):
                part = _select(data, slice(k, k + chunk))
                mask = torch.ones(part.clouds.shape[:2], dtype=torch.bool)
                start = time.perf_counter()
                labels = _segmenter(name, part.labels, network)(part.clouds, mask)
                seconds += time.perf_counter() - start
                parts.append(score_labels(part, labels, recognition))
            values = {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
            errors = values.pop("centre_errors")
            values["milliseconds"] = torch.full_like(
                values["mean_iou"], 1000.0 * seconds / max(len(data.counts), 1)
            )
            table = aggregate_by_object_count(values, data.counts, _present(data.counts))
            tables.append(_with_centre_p50(table, errors, data.counts))
        markdown.append(f"**{title}** ({clouds[title]} clouds)\n\n"
                        + to_markdown(tables, list(segmenters), SEGMENTATION_COLUMNS))  # fmt: skip
        data_json[title] = _rows(tables, list(segmenters))
    return {"markdown": "\n".join(markdown), "json": data_json, "clouds": clouds}


def _present(counts: Tensor) -> tuple[CountGroup, ...]:
    have = set(counts.tolist())
    return tuple(c for c in SEGMENTATION_COUNTS if isinstance(c, int) and c in have)


def _select(data: SegmentationClouds, part: slice) -> SegmentationClouds:
    return SegmentationClouds(
        data.clouds[part], data.labels[part], data.counts[part], data.centres[part]
    )


def _rows(tables: list[MetricTable], methods: list[str]) -> list[dict[str, Any]]:
    """The tables' JSON rows; an infinite centre error (more than half of the row's objects
    unmatched) is written as null, as an undefined one."""
    import json

    finite = [
        replace(t, rows=tuple(
            replace(r, values={k: v if math.isfinite(v) else math.nan for k, v in r.values.items()})
            for r in t.rows
        ))
        for t in tables
    ]  # fmt: skip
    rows: list[dict[str, Any]] = json.loads(to_json(finite, methods))["rows"]
    return rows
