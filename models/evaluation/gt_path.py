"""``sqpd eval``: the thesis's GT-path evaluation (Table 4.1) on our test split.

Rows, each by object count 2, 3, 4 and Total (scenes with one object are left out, as in the
thesis): the bundled dynamics network without and with repulsion, and with MuJoCo
depenetration or minimum-translation separation (python-fcl) instead of repulsion; optionally
the imported official network without and with repulsion; and, for scale, "no motion" (every
object left where it was). Metrics: position error (cm, xy), orientation error (degrees, modulo
each box's symmetry, over boxes) and penetration ratio (%, measured by
:data:`~sqpd.models.measurement.MEASUREMENT`). Writes Markdown and JSON.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.data import SCENE_FIELDS, dataset_hash, load_split_arrays, scenes_from_arrays
from sqpd.models.evaluation.tables import aggregate_by_object_count, to_json, to_markdown
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch


@dataclass(frozen=True)
class TestScenes:
    """The test split: before scenes, true after poses, pushes."""

    before: SceneBatch
    after: SceneBatch
    push_start: Tensor
    push_direction: Tensor

    @property
    def object_counts(self) -> Tensor:
        return self.before.mask.sum(-1)


def multi_object_arrays(
    data: str | Path, split: str, fields: tuple[str, ...], limit: int | None
) -> dict[str, Tensor]:
    """``fields`` of the clean pushes of ``split`` with 2 or more objects (at most ``limit``):
    the scenes every evaluation section scores (the thesis leaves one-object scenes out)."""
    arrays = load_split_arrays(data, split, fields)
    keep = arrays["n_objects"] >= 2
    return {k: v[keep][:limit] for k, v in arrays.items()}


def scored_scenes(arrays: dict[str, Tensor]) -> TestScenes:
    """The :class:`TestScenes` of :data:`SCENE_FIELDS` arrays."""
    return TestScenes(
        scenes_from_arrays(arrays, "before"),
        scenes_from_arrays(arrays, "after"),
        arrays["push_start"].double(),
        arrays["push_direction"].double(),
    )


def load_test_scenes(data: str | Path, split: str = "test", limit: int | None = None) -> TestScenes:
    """Clean pushes of ``split`` with 2 or more objects (at most ``limit``)."""
    return scored_scenes(multi_object_arrays(data, split, SCENE_FIELDS, limit))


def per_scene_metrics(predicted: SceneBatch, truth: SceneBatch) -> dict[str, Tensor]:
    """(B,) position error (cm), box orientation error (deg), penetration ratio (%)."""
    mask = truth.mask
    return {
        "position_error": metrics.scene_position_error(predicted.positions, truth.positions, mask),
        "orientation_error": metrics.scene_orientation_error(
            predicted.quaternions, truth.quaternions, truth.sizes, truth.exponents, mask
        ),
        "penetration_ratio": metrics.penetration_ratio(predicted),
    }


def predict_split(
    pipeline: GTPipeline, test: TestScenes, chunk: int = 256
) -> tuple[SceneBatch, SceneBatch]:
    """The predicted and the repulsed scenes (B scenes each) of the whole split, in chunks."""
    predicted, repulsed = [], []
    for k in range(0, test.before.num_scenes, chunk):
        part = slice(k, k + chunk)
        step = pipeline.predict(
            test.before.select(part), test.push_start[part], test.push_direction[part], TABLE_Z
        )
        predicted.append(step.predicted)
        assert step.repulsed is not None
        repulsed.append(step.repulsed)
    return SceneBatch.cat(predicted), SceneBatch.cat(repulsed)


class PoseResult(Protocol):
    """What a post-processing method returns for one scene of N slots."""

    @property
    def positions(self) -> Tensor:
        """(N, 3) positions, metres, world frame."""

    @property
    def quaternions(self) -> Tensor:
        """(N, 4) orientations (x, y, z, w), world frame."""


def postprocessed(predicted: SceneBatch, method: Callable[[SceneBatch], PoseResult]) -> SceneBatch:
    """``predicted`` with every scene replaced by ``method``'s poses for it (one scene at a
    time, as :mod:`sqpd.models.evaluation.baselines` works)."""
    positions, quaternions = predicted.positions.clone(), predicted.quaternions.clone()
    for b in range(predicted.num_scenes):
        result = method(predicted.select(slice(b, b + 1)))
        positions[b], quaternions[b] = result.positions, result.quaternions
    return predicted.with_poses(positions, quaternions)


def mujoco_rows(predicted: SceneBatch, table_z: float) -> SceneBatch:
    """``predicted`` depenetrated scene by scene in MuJoCo (see :mod:`.baselines`)."""
    from sqpd.models.evaluation.baselines import mujoco_depenetrate

    return postprocessed(predicted, partial(mujoco_depenetrate, table_z=table_z))


def min_translation_rows(predicted: SceneBatch) -> SceneBatch:
    """``predicted`` separated scene by scene by planar minimum translations (python-fcl)."""
    from sqpd.models.evaluation.baselines import min_translation_separate

    return postprocessed(predicted, min_translation_separate)


def evaluate_gt_path(
    data: str | Path,
    dynamics: str | Path,
    repulsion: RepulsionConfig,
    official: str | Path | None = None,
    limit: int | None = None,
    mujoco: bool = True,
    min_translation: bool = True,
) -> dict[str, Any]:
    """Run the GT-path evaluation; returns the tables (Markdown and JSON) and provenance.

    ``mujoco`` and ``min_translation`` add the rows of a user's obvious alternatives to
    repulsion: the network's prediction loaded into MuJoCo and stepped until no two objects
    penetrate deeper than 0.5 mm, and the prediction's objects slid apart in the table plane by
    python-fcl's exact penetration depths until no pair is deeper than 0.5 mm.
    """
    test = load_test_scenes(data, limit=limit)
    counts = test.object_counts
    rows: dict[str, dict[str, Tensor]] = {
        "no motion": per_scene_metrics(test.before, test.after),
    }
    timings: dict[str, float] = {}
    models = {"ours": dynamics} | ({"official": official} if official is not None else {})
    for name, path in models.items():
        pipeline = GTPipeline(load_dynamics(path), repulsion)
        start = time.perf_counter()
        predicted, repulsed = predict_split(pipeline, test)
        timings[name] = time.perf_counter() - start
        rows[f"{name} w/o repulsion"] = per_scene_metrics(predicted, test.after)
        rows[f"{name} with repulsion"] = per_scene_metrics(repulsed, test.after)
        if name == "ours" and mujoco:
            start = time.perf_counter()
            rows["ours + MuJoCo depenetration"] = per_scene_metrics(
                mujoco_rows(predicted, TABLE_Z), test.after
            )
            timings["mujoco"] = time.perf_counter() - start
        if name == "ours" and min_translation:
            start = time.perf_counter()
            rows["ours + minimum-translation separation"] = per_scene_metrics(
                min_translation_rows(predicted), test.after
            )
            timings["min_translation"] = time.perf_counter() - start
    present = tuple(sorted(set(counts.tolist())))
    tables = [aggregate_by_object_count(v, counts, present) for v in rows.values()]
    methods = list(rows)
    return {
        "markdown": to_markdown(tables, methods, bold_best=False),
        "json": json.loads(to_json(tables, methods)),
        "scenes": int(test.before.num_scenes),
        "object_counts": present,
        "data_hash": dataset_hash(data),
        "dynamics": str(dynamics),
        "official": None if official is None else str(official),
        "repulsion": repr(repulsion),
        "seconds": timings,
        "machine": f"{platform.platform()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads",
    }


def write_report(result: dict[str, Any], out_markdown: Path, command: str, key: str = "gt") -> None:
    """Write (or replace) a GT-path section (``key``) of the report (see :mod:`.report`)."""
    from sqpd.models.evaluation.report import section, write_sections

    counts = result["object_counts"]
    notes = (
        f"Test split: {result['scenes']} clean pushes with {counts[0]}–{counts[-1]} objects, "
        f"data hash `{result['data_hash'][:16]}`. Repulsion: `{result['repulsion']}`."
    )
    write_sections(out_markdown, [section(key, command, result["markdown"], result["json"], notes)])
