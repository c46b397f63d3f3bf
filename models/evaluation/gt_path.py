"""``sqpd eval``: the thesis's GT-path evaluation (Table 4.1) on a test split.

Rows, each by object count 2, 3, 4, 5–6 (those present) and Total (scenes with one object are
left out, as in the thesis): the bundled dynamics network without and with repulsion, and with
MuJoCo depenetration or minimum-translation separation (python-fcl) instead of repulsion;
optionally the thesis-protocol network and the imported official network without and with
repulsion, and MuJoCo re-simulation of each push with the friction unknown
(:mod:`sqpd.client.sim.resimulate`, the physical floor); and, for scale, "no motion" (every
object left where it was). Metrics: position error (cm, xy; over all objects, the pushed one
and the others), orientation error (degrees, modulo each box's symmetry, over boxes) and
penetration ratio (%, measured by :data:`~sqpd.models.measurement.MEASUREMENT`). Writes
Markdown and JSON.
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.data import SCENE_FIELDS, dataset_hash, load_split_arrays, scenes_from_arrays
from sqpd.models.evaluation.tables import (
    DYNAMICS_COLUMNS,
    CountGroup,
    aggregate_by_object_count,
    to_json,
    to_markdown,
)
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch

if TYPE_CHECKING:  # MuJoCo is imported only when a re-simulation runs
    from sqpd.client.sim.resimulate import ResimulationConfig


#: Rows of the GT tables: object counts 2, 3, 4 and the group 5–6.
COUNT_GROUPS: tuple[CountGroup, ...] = (2, 3, 4, (5, 6))


def present_groups(object_counts: Tensor) -> list[CountGroup]:
    """The rows of :data:`COUNT_GROUPS` that hold at least one of ``object_counts``."""
    present = set(object_counts.tolist())
    return [g for g in COUNT_GROUPS if set(g if isinstance(g, tuple) else (g,)) & present]


@dataclass(frozen=True)
class TestScenes:
    """The test split: before scenes, true after poses, pushes (and, where loaded, the index
    of the pushed object, (B,) long, and the records' other fields)."""

    before: SceneBatch
    after: SceneBatch
    push_start: Tensor
    push_direction: Tensor
    push_object: Tensor | None = field(default=None, kw_only=True)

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
    """The :class:`TestScenes` of :data:`SCENE_FIELDS` arrays (and ``push_object`` if there)."""
    return TestScenes(
        scenes_from_arrays(arrays, "before"),
        scenes_from_arrays(arrays, "after"),
        arrays["push_start"].double(),
        arrays["push_direction"].double(),
        push_object=arrays["push_object"].long() if "push_object" in arrays else None,
    )


def load_test_scenes(data: str | Path, split: str = "test", limit: int | None = None) -> TestScenes:
    """Clean pushes of ``split`` with 2 or more objects (at most ``limit``)."""
    return scored_scenes(multi_object_arrays(data, split, (*SCENE_FIELDS, "push_object"), limit))


def per_scene_metrics(
    predicted: SceneBatch, truth: SceneBatch, push_object: Tensor | None = None
) -> dict[str, Tensor]:
    """(B,) position error (cm), box orientation error (deg), penetration ratio (%); with
    ``push_object`` (B,) also the position error of the pushed object and the mean over the
    others (cm)."""
    mask = truth.mask
    per_object = metrics.position_error(predicted.positions, truth.positions, mask)
    out = {
        "position_error": metrics.scene_mean(per_object),
        "orientation_error": metrics.scene_orientation_error(
            predicted.quaternions, truth.quaternions, truth.sizes, truth.exponents, mask
        ),
        "penetration_ratio": metrics.penetration_ratio(predicted),
    }
    if push_object is not None:
        pushed = torch.arange(mask.shape[1]) == push_object[:, None]
        nan = torch.full_like(per_object, float("nan"))
        out["pushed_position_error"] = metrics.scene_mean(torch.where(pushed, per_object, nan))
        out["others_position_error"] = metrics.scene_mean(torch.where(pushed, nan, per_object))
    return out


def predict_split(
    pipeline: GTPipeline, test: TestScenes, chunk: int = 256, repulse: bool = True
) -> tuple[SceneBatch, SceneBatch]:
    """The predicted and the repulsed scenes (B scenes each) of the whole split, in chunks
    (without ``repulse``, the predicted scenes twice)."""
    predicted, repulsed = [], []
    for k in range(0, test.before.num_scenes, chunk):
        part = slice(k, k + chunk)
        step = pipeline.predict(
            test.before.select(part), test.push_start[part], test.push_direction[part], TABLE_Z,
            use_repulsion=repulse,
        )  # fmt: skip
        predicted.append(step.predicted)
        repulsed.append(step.repulsed if step.repulsed is not None else step.predicted)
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


def resimulated_scenes(
    arrays: dict[str, Tensor], test: TestScenes, config: ResimulationConfig
) -> SceneBatch:
    """The test pushes (``arrays``, the records ``test`` was made of, with the
    re-simulation's fields) re-simulated in MuJoCo with the friction drawn anew (the mean of
    ``config.draws`` outcomes per push), as a scene batch in the test scenes' slots."""
    from sqpd.client.sim.resimulate import RESIMULATION_FIELDS, resimulate

    records = {k: arrays[k].numpy() for k in RESIMULATION_FIELDS}
    positions, quaternions = resimulate(records, config)
    return test.before.with_poses(torch.from_numpy(positions), torch.from_numpy(quaternions))


def evaluate_gt_path(
    data: str | Path,
    dynamics: str | Path,
    repulsion: RepulsionConfig,
    official: str | Path | None = None,
    limit: int | None = None,
    mujoco: bool = True,
    min_translation: bool = True,
    thesis: str | Path | None = None,
    resimulation: ResimulationConfig | None = None,
) -> dict[str, Any]:
    """Run the GT-path evaluation on the test split of ``data``; returns the tables (Markdown
    and JSON) and provenance.

    ``mujoco`` and ``min_translation`` add the rows of a user's obvious alternatives to
    repulsion: the network's prediction loaded into MuJoCo and stepped until no two objects
    penetrate deeper than 0.5 mm, and the prediction's objects slid apart in the table plane by
    python-fcl's exact penetration depths until no pair is deeper than 0.5 mm. ``thesis`` (a
    network trained by the thesis's protocol) and ``official`` add rows for those networks;
    ``resimulation`` adds the row of MuJoCo re-simulating every push with unknown friction.
    """
    fields: tuple[str, ...] = (*SCENE_FIELDS, "push_object")
    if resimulation is not None:
        from sqpd.client.sim.resimulate import RESIMULATION_FIELDS

        fields = tuple(dict.fromkeys((*fields, *RESIMULATION_FIELDS)))
    arrays = multi_object_arrays(data, "test", fields, limit)
    test = scored_scenes(arrays)
    counts = test.object_counts
    push = test.push_object
    rows: dict[str, dict[str, Tensor]] = {
        "no motion": per_scene_metrics(test.before, test.after, push),
    }
    timings: dict[str, float] = {}
    models = (
        {"ours": dynamics}
        | ({"thesis-protocol": thesis} if thesis is not None else {})
        | ({"official": official} if official is not None else {})
    )
    for name, path in models.items():
        pipeline = GTPipeline(load_dynamics(path), repulsion)
        start = time.perf_counter()
        predicted, repulsed = predict_split(pipeline, test)
        timings[name] = time.perf_counter() - start
        rows[f"{name} w/o repulsion"] = per_scene_metrics(predicted, test.after, push)
        rows[f"{name} with repulsion"] = per_scene_metrics(repulsed, test.after, push)
        if name == "ours" and mujoco:
            start = time.perf_counter()
            rows["ours + MuJoCo depenetration"] = per_scene_metrics(
                mujoco_rows(predicted, TABLE_Z), test.after, push
            )
            timings["mujoco"] = time.perf_counter() - start
        if name == "ours" and min_translation:
            start = time.perf_counter()
            rows["ours + minimum-translation separation"] = per_scene_metrics(
                min_translation_rows(predicted), test.after, push
            )
            timings["min_translation"] = time.perf_counter() - start
    if resimulation is not None:
        start = time.perf_counter()
        resimulated = resimulated_scenes(arrays, test, resimulation)
        rows[f"MuJoCo re-simulation, friction unknown ({resimulation.draws} draws)"] = (
            per_scene_metrics(resimulated, test.after, push)
        )
        timings["resimulation"] = time.perf_counter() - start
    present = sorted(set(counts.tolist()))
    tables = [aggregate_by_object_count(v, counts, present_groups(counts)) for v in rows.values()]
    methods = list(rows)
    return {
        "markdown": to_markdown(tables, methods, DYNAMICS_COLUMNS, bold_best=False),
        "json": json.loads(to_json(tables, methods)),
        "scenes": int(test.before.num_scenes),
        "object_counts": tuple(present),
        "data_hash": dataset_hash(data),
        "dynamics": str(dynamics),
        "thesis": None if thesis is None else str(thesis),
        "official": None if official is None else str(official),
        "repulsion": repr(repulsion),
        "resimulation": None if resimulation is None else repr(resimulation),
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
