"""Closed-loop pushing from the camera: ``sqpd eval --sections loop``.

Each sequence of the ``sequences`` split is one scene pushed K times in MuJoCo; before every
push the depth camera re-observes the table (the record's ``cloud_before``: the scene the last
push left). A loop recognises the objects in that cloud, predicts the push (with repulsion, as
the service answers) and scores the prediction against the simulation:

* flow error (cm, §4.2.2) of the push, from the true scene before it to the truth after it;
* wrong object count: the cloud's segments ≠ its true objects (those with at least the
  pipeline's 50 points in the cloud);
* identities kept: a true object keeps its identity through step k when at every step up to k
  a segment covers it (IoU ≥ 0.5 after Hungarian matching) and, from the second step on, that
  segment's object continues the object of the step before (with a prior: the prior slot it
  continues; without one: the same index in the answer, all a client could go by). Over the
  objects visible in every cloud of the sequence.

Loops: ground-truth segmentation (the reference: the dataset's point labels), and each
segmenter without and with the prior (the last step's repulsed prediction,
:func:`sqpd.models.prior.segment_with_prior`; the first step has no prior).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.data import scenes_from_arrays
from sqpd.models.evaluation.multistep import sequence_arrays
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork, match_labels
from sqpd.models.pipeline import GTPipeline, RPipeline
from sqpd.models.prior import segment_with_prior
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import LabelSegmenter, make_segmenter, segment_counts

GROUND_TRUTH = "ground-truth"
PRIOR_SUFFIX = " + prior"
#: A true object is covered by its matched segment when their IoU is at least this.
COVERED_IOU = 0.5


@dataclass(frozen=True)
class LoopSequences:
    """B sequences of K pushes, per step k (lists of K).

    Attributes:
        before, after: the true scenes before and after push k (world frame, float64).
        push_starts, push_directions: (B, 3) metres / unit directions.
        clouds: (B, P, 3) float32 camera points before push k, metres (table removed).
        labels: (B, P) long true object of each point (−1 none).
        visible: (B, O) bool, the objects with at least ``min_points`` points in every cloud.
    """

    before: list[SceneBatch]
    after: list[SceneBatch]
    push_starts: list[Tensor]
    push_directions: list[Tensor]
    clouds: list[Tensor]
    labels: list[Tensor]
    visible: Tensor

    @property
    def steps(self) -> int:
        return len(self.before)

    def select(self, part: slice) -> LoopSequences:
        return LoopSequences(
            [s.select(part) for s in self.before], [s.select(part) for s in self.after],
            [t[part] for t in self.push_starts], [t[part] for t in self.push_directions],
            [t[part] for t in self.clouds], [t[part] for t in self.labels], self.visible[part],
        )  # fmt: skip


def load_loop_sequences(
    data: str | Path, steps: int, limit: int | None = None, min_points: int = 50
) -> LoopSequences:
    """The clean sequences of ``data``'s ``sequences`` split with every step's cloud."""
    grouped = sequence_arrays(data, steps, limit, ("cloud_before", "labels_before"))

    def at(k: int) -> dict[str, Tensor]:
        return {n: torch.from_numpy(np.ascontiguousarray(v[:, k])) for n, v in grouped.items()}

    per_step = [at(k) for k in range(steps)]
    labels = [s["labels_before"].long() - 1 for s in per_step]  # stored: i + 1 = object i
    slots = grouped["sq_size"].shape[2]
    visible = torch.ones(len(labels[0]), slots, dtype=torch.bool)
    for step in labels:
        seen = torch.stack([(step == i).sum(-1) for i in range(slots)], -1)
        visible &= seen >= min_points
    return LoopSequences(
        before=[scenes_from_arrays(s, "before") for s in per_step],
        after=[scenes_from_arrays(s, "after") for s in per_step],
        push_starts=[s["push_start"].double() for s in per_step],
        push_directions=[s["push_direction"].double() for s in per_step],
        clouds=[s["cloud_before"].float() for s in per_step],
        labels=labels,
        visible=visible,
    )


def covering_segments(labels: Tensor, truth: Tensor, slots: int) -> Tensor:
    """(B, O) long: the segment of ``labels`` (B, P) matched to each true object of ``truth``
    (B, P; objects 0 … O−1, −1 none) by Hungarian matching, −1 where their IoU is below
    :data:`COVERED_IOU` (the object is merged into another, split, or missed)."""
    k = max(int(labels.max()) + 1, slots, 1)
    one_hot = torch.nn.functional.one_hot(labels.clamp_min(0), k) * (labels >= 0)[..., None]
    counts = torch.full((len(labels),), slots, dtype=torch.long)
    match = match_labels(one_hot.float(), truth, counts, hard=False)
    segment = match.permutation[:, :slots]
    return torch.where(match.iou[:, :slots] >= COVERED_IOU, segment, torch.full_like(segment, -1))


def run_loop(
    seq: LoopSequences,
    gt: GTPipeline,
    recognition: RecognitionNetwork,
    segmentation: SegmentationNetwork | None,
    loop: str,
) -> dict[str, list[Tensor]]:
    """One loop over ``seq``: per step, (B,) flow error (cm), wrong count (0/100) and
    (B, O) bool identity kept so far (NaN-free; meaningful where ``seq.visible``)."""
    with_prior = loop.endswith(PRIOR_SUFFIX)
    name = loop.removesuffix(PRIOR_SUFFIX)
    slots = seq.visible.shape[1]
    rows: dict[str, list[Tensor]] = {"flow_error": [], "wrong_count": [], "kept": []}
    prior: SceneBatch | None = None
    previous = torch.full((len(seq.visible), slots), -1, dtype=torch.long)
    kept = torch.ones(len(seq.visible), slots, dtype=torch.bool)
    for k in range(seq.steps):
        clouds, truth = seq.clouds[k], seq.labels[k]
        mask = torch.ones(clouds.shape[:2], dtype=torch.bool)
        segmenter = (LabelSegmenter(truth) if name == GROUND_TRUTH
                     else make_segmenter(name, segmentation))  # fmt: skip
        r_path = RPipeline(segmenter, recognition, gt)
        if with_prior and prior is not None:
            labels, continued = segment_with_prior(r_path, clouds, prior, mask)
        else:
            labels = r_path.segment(clouds, mask)
            width = max(int(labels.max()) + 1, 1)
            continued = torch.arange(width).expand(len(labels), width)
        recognised, _ = r_path.recognize_segments(clouds, labels, TABLE_Z)
        step = gt.predict(recognised, seq.push_starts[k], seq.push_directions[k], TABLE_Z)
        final = step.final
        after = seq.after[k]
        rows["flow_error"].append(
            metrics.flow_error(seq.before[k], after.positions, after.quaternions, recognised,
                               final.positions, final.quaternions)
        )  # fmt: skip
        present = seq.before[k].mask & torch.stack(
            [(truth == i).sum(-1) >= r_path.min_points for i in range(slots)], -1
        )
        rows["wrong_count"].append(100.0 * (segment_counts(labels) != present.sum(-1)).double())
        covering = covering_segments(labels, truth, slots)
        if name != GROUND_TRUTH:
            kept &= covering >= 0
            if k > 0:
                lineage = continued.gather(
                    1, covering.clamp_min(0).clamp_max(continued.shape[1] - 1)
                )
                kept &= (lineage == previous) & (previous >= 0)
        rows["kept"].append(kept.clone())
        previous = covering
        prior = final
    return rows


def evaluate_closed_loop(
    data: str | Path,
    gt: GTPipeline,
    recognition: RecognitionNetwork,
    segmentation: SegmentationNetwork | None,
    segmenters: tuple[str, ...] = ("euclidean",),
    steps: int = 5,
    limit: int | None = None,
    chunk: int = 32,
) -> dict[str, Any]:
    """The loop table: one block of K rows (steps) per loop (ground truth, then each segmenter
    without and with the prior); returns Markdown, JSON and the sequence count."""
    seq = load_loop_sequences(data, steps, limit)
    loops = [GROUND_TRUTH, *(f"{s}{suffix}" for s in segmenters for suffix in ("", PRIOR_SUFFIX))]
    results: dict[str, dict[str, list[Tensor]]] = {}
    total = len(seq.visible)
    for loop in loops:
        parts = [
            run_loop(seq.select(slice(i, i + chunk)), gt, recognition, segmentation, loop)
            for i in range(0, total, chunk)
        ]
        results[loop] = {
            key: [torch.cat([p[key][k] for p in parts]) for k in range(steps)] for key in parts[0]
        }
    table = _table(results, seq.visible, steps)
    return {
        "markdown": loop_markdown(table, steps),
        "json": {"loops": table},
        "sequences": total,
        "objects": int(seq.visible.sum()),
        "object_counts": {
            str(n): int((seq.before[0].counts == n).sum())
            for n in sorted(set(seq.before[0].counts.tolist()))
        },
    }


def _table(
    results: dict[str, dict[str, list[Tensor]]], visible: Tensor, steps: int
) -> dict[str, list[dict[str, float | None]]]:
    reference = results[GROUND_TRUTH]["flow_error"]
    out: dict[str, list[dict[str, float | None]]] = {}
    for loop, rows in results.items():
        out[loop] = []
        for k in range(steps):
            flow = float(rows["flow_error"][k].nanmean())
            kept = None if loop == GROUND_TRUTH else (
                100.0 * float(rows["kept"][k][visible].double().mean())
            )  # fmt: skip
            out[loop].append({
                "flow_error": flow,
                "flow_ratio": flow / float(reference[k].nanmean()),
                "wrong_count": float(rows["wrong_count"][k].mean()),
                "identity_kept": kept,
            })  # fmt: skip
    return out


def loop_markdown(table: dict[str, list[dict[str, float | None]]], steps: int) -> str:
    """One block of rows (step 1 … K) per loop."""
    lines = [
        "| Loop | Step | Flow error (cm) | ÷ ground truth | Wrong count (%) | Identity kept (%) |",
        "| :--- | :---: | :---: | :---: | :---: | :---: |",
    ]
    for loop, rows in table.items():
        for k, row in enumerate(rows):
            kept = row["identity_kept"]
            cells = [
                loop if k == 0 else "", str(k + 1), f"{row['flow_error']:.3f}",
                f"{row['flow_ratio']:.2f}", f"{row['wrong_count']:.1f}",
                "—" if kept is None else f"{kept:.1f}",
            ]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ = ["LoopSequences", "evaluate_closed_loop", "load_loop_sequences", "run_loop"]
