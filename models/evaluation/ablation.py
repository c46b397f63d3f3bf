"""``sqpd eval --sections ablation``: each dynamics training run scored on one validation split.

A folder holds one sub-folder per training run (``sqpd train dynamics --out FOLDER/NAME``), in
the order the changes were made (sorted by name). Every run's best checkpoint predicts the
validation split of the given dataset (GT path, no repulsion), and the table lists the run, the
training flags it differs by from the first run, and the errors (all objects, the pushed one,
the others, and box yaw; means over scenes of 2 or more objects).
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

import torch

from sqpd.models.checkpoints import load_dynamics, read_sidecar
from sqpd.models.evaluation.gt_path import (
    COUNT_GROUPS,
    load_test_scenes,
    per_scene_metrics,
    predict_split,
)
from sqpd.models.evaluation.tables import DYNAMICS_COLUMNS, aggregate_by_object_count
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig

#: Columns of the ablation table (the dynamics columns without the penetration ratio).
ABLATION_COLUMNS = DYNAMICS_COLUMNS[:4]


def _flags(command: str) -> list[str]:
    """The training command's options, without the data and output folders."""
    words = shlex.split(command)
    out, skip = [], False
    for word in words[3:]:
        if skip:
            skip = False
        elif word in ("--out", "--data", "--threads"):
            skip = True
        else:
            out.append(word)
    return out


def evaluate_ablation(data: str | Path, runs: Path, limit: int | None = None) -> dict[str, Any]:
    """Score every run under ``runs`` on the ``val`` split of ``data``."""
    folders = sorted(p.parent for p in runs.glob("*/best.json"))
    if not folders:
        raise ValueError(f"no training runs (*/best.json) under {runs}")
    val = load_test_scenes(data, "val", limit)
    counts = val.object_counts
    groups = [g for g in COUNT_GROUPS if set(g if isinstance(g, tuple) else (g,)) & set(counts.tolist())]
    first: list[str] | None = None
    lines = [
        "| Run | Change (training flags beyond the first run's) | "
        + " | ".join(h for _, h in ABLATION_COLUMNS)
        + " |",
        "| :--- | :--- |" + " :---: |" * len(ABLATION_COLUMNS),
    ]
    rows = []
    for folder in folders:
        sidecar = read_sidecar(folder / "best")
        flags = _flags(sidecar["training"]["command"])
        first = flags if first is None else first
        change = " ".join(f for f in flags if f not in first) or "(baseline)"
        predicted, _ = predict_split(
            GTPipeline(load_dynamics(folder / "best"), RepulsionConfig()), val, repulse=False
        )
        metrics = per_scene_metrics(predicted, val.after, val.push_object)
        total = aggregate_by_object_count(metrics, counts, groups).row("Total")
        values = [total.values[key] for key, _ in ABLATION_COLUMNS]
        lines.append(
            f"| {folder.name} | `{change}` | " + " | ".join(f"{v:.3f}" for v in values) + " |"
        )
        epoch = json.loads(json.dumps(sidecar.get("metrics", {}))).get("epoch")
        rows.append(
            {"run": folder.name, "flags": flags, "epoch": epoch}
            | {key: total.values[key] for key, _ in ABLATION_COLUMNS}
        )
    notes = (
        f"Validation split of `{data}`: {int(val.before.num_scenes)} clean pushes with 2–6 "
        f"objects; each run's best checkpoint (lowest validation position error), no repulsion. "
        f"Runs: `{runs}`; torch {torch.__version__}."
    )
    return {"markdown": "\n".join(lines) + "\n", "json": {"rows": rows}, "notes": notes}
