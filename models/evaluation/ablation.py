"""``sqpd eval --sections ablation``: each dynamics training run scored on one validation split.

A folder holds one sub-folder per training run (``sqpd train dynamics --out FOLDER/NAME``), in
the order the changes were made (sorted by name). Every run's best checkpoint predicts the
validation split of the given dataset (GT path, no repulsion), and the table lists the run, the
training options that differ from the previous run's (one change at a time), and the errors
(all objects, the pushed one, the others, and box yaw; means over scenes of 2 or more objects).
"""

from __future__ import annotations

import math
import shlex
from pathlib import Path
from typing import Any

import torch

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.checkpoints import load_dynamics, read_sidecar
from sqpd.models.evaluation.gt_path import (
    load_test_scenes,
    per_scene_metrics,
    predict_split,
    present_groups,
)
from sqpd.models.evaluation.multistep import load_sequences
from sqpd.models.evaluation.tables import DYNAMICS_COLUMNS, aggregate_by_object_count
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig

#: Columns of the ablation table (the dynamics columns without the penetration ratio).
ABLATION_COLUMNS = DYNAMICS_COLUMNS[:4]
#: Chained pushes of the multi-step column.
CHAINED_PUSHES = 5


def _flags(command: str) -> dict[str, str]:
    """The training command's options (``--name`` → value, "" for a switch), without the
    output folder and the thread count."""
    words = shlex.split(command)[3:]
    options: dict[str, str] = {}
    for k, word in enumerate(words):
        if word.startswith("--") and word not in ("--out", "--threads"):
            following = words[k + 1] if k + 1 < len(words) else "--"
            options[word] = "" if following.startswith("--") else following
    return options


def _change(flags: dict[str, str], previous: dict[str, str] | None) -> str:
    if previous is None:
        return "(first run)"
    changed = [f"{k} {v}".strip() for k, v in flags.items() if previous.get(k) != v]
    changed += [f"no {k}" for k in previous if k not in flags]
    return " ".join(changed) or "(same flags)"


def evaluate_ablation(data: str | Path, runs: Path, limit: int | None = None) -> dict[str, Any]:
    """Score every run under ``runs`` on the ``val`` split of ``data``, and on its
    ``sequences`` split after :data:`CHAINED_PUSHES` chained predictions (when it has one)."""
    folders = sorted(p.parent for p in runs.glob("*/best.json"))
    if not folders:
        raise ValueError(f"no training runs (*/best.json) under {runs}")
    val = load_test_scenes(data, "val", limit)
    counts = val.object_counts
    groups = present_groups(counts)
    try:
        sequences = load_sequences(data, CHAINED_PUSHES, limit)
    except ValueError:  # no sequences split of that length
        sequences = None
    previous: dict[str, str] | None = None
    lines = [
        "| Run | Change (training flags beyond the previous run's) | "
        + " | ".join(h for _, h in ABLATION_COLUMNS)
        + f" | after {CHAINED_PUSHES} chained pushes (cm) |",
        "| :--- | :--- |" + " :---: |" * (len(ABLATION_COLUMNS) + 1),
    ]
    rows = []
    for folder in folders:
        sidecar = read_sidecar(folder / "best")
        flags = _flags(sidecar["training"]["command"])
        change, previous = _change(flags, previous), flags
        pipeline = GTPipeline(load_dynamics(folder / "best"), RepulsionConfig())
        predicted, _ = predict_split(pipeline, val, repulse=False)
        metrics = per_scene_metrics(predicted, val.after, val.push_object)
        total = aggregate_by_object_count(metrics, counts, groups).row("Total")
        chained = math.nan
        if sequences is not None:
            steps = pipeline.rollout(
                sequences.before, sequences.push_starts, sequences.push_directions, TABLE_Z,
                False,
            )  # fmt: skip
            last = per_scene_metrics(steps[-1].final, sequences.truth[-1])["position_error"]
            chained = float(last.nanmean())
        values = [total.values[key] for key, _ in ABLATION_COLUMNS] + [chained]
        lines.append(
            f"| {folder.name} | `{change}` | " + " | ".join(f"{v:.3f}" for v in values) + " |"
        )
        epoch = sidecar.get("metrics", {}).get("epoch")
        rows.append(
            {"run": folder.name, "flags": flags, "epoch": epoch}
            | {key: total.values[key] for key, _ in ABLATION_COLUMNS}
            | {"chained_position_error": None if math.isnan(chained) else chained}
        )
    chained_note = (
        f" The last column: position error after {CHAINED_PUSHES} chained predictions on the "
        f"{int(sequences.before.num_scenes)} clean sequences of its `sequences` split."
        if sequences is not None
        else ""
    )
    notes = (
        f"Validation split of `{data}`: {int(val.before.num_scenes)} clean pushes with 2–6 "
        f"objects; each run's best checkpoint (lowest validation position error), no repulsion. "
        f"Runs: `{runs}`; torch {torch.__version__}.{chained_note}"
    )
    return {"markdown": "\n".join(lines) + "\n", "json": {"rows": rows}, "notes": notes}
