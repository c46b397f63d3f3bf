"""``sqpd eval --steps K``: chained predictions on the dataset's push sequences (thesis §5.2.2).

Each sequence is one scene pushed K times in a row in MuJoCo. The pipeline predicts the first
push from the true scene, then every later push from its own previous answer (the repulsed one
when repulsion is on), and after each step k the prediction is scored against the simulated
truth after k pushes. Only sequences whose K pushes all ended clean (status ok) and that hold
2 or more objects are used.

GT path: the true objects are given once, before the first push. R path: the objects are
recognised once from the first cloud, then rolled out; scored by the flow error between the
scene before the first push and the truth after k pushes (§4.2.2), which needs no matching
between recognised and true objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models import metrics
from sqpd.models.data import SCENE_FIELDS, load_split_arrays, scenes_from_arrays
from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.models.pipeline import GTPipeline, GTPrediction, RPipeline
from sqpd.models.scene import SceneBatch

SEQUENCE_FIELDS = (*SCENE_FIELDS, "cloud_before", "scene_index", "step", "status", "n_objects")


@dataclass(frozen=True)
class PushSequences:
    """B sequences of K pushes each.

    Attributes:
        before: the B scenes before the first push (true objects, world frame).
        truth: K scenes, the true poses after pushes 1..K.
        push_starts, push_directions: K tensors (B, 3), metres / unit directions.
        clouds: (B, P, 3) the camera cloud before the first push, metres (table removed).
    """

    before: SceneBatch
    truth: list[SceneBatch]
    push_starts: list[Tensor]
    push_directions: list[Tensor]
    clouds: Tensor

    @property
    def steps(self) -> int:
        return len(self.truth)

    @property
    def object_counts(self) -> Tensor:
        return self.before.mask.sum(-1)


def sequence_arrays(
    data: str | Path, steps: int, limit: int | None = None, fields: tuple[str, ...] = ()
) -> dict[str, np.ndarray[Any, Any]]:
    """The clean sequences of the ``sequences`` split as (B, ``steps``, ...) arrays of
    :data:`SEQUENCE_FIELDS` and ``fields``, the first ``limit`` of them: sequences whose first
    ``steps`` pushes all ended clean and that hold 2 or more objects.

    Raises:
        ValueError: ``steps`` < 1 or longer than the stored sequences, or no usable sequence.
    """
    manifest = fmt.read_manifest(Path(data))
    if "sequences" not in manifest["splits"]:
        raise ValueError(f"{data} has no 'sequences' split (sqpd data generate --sequences N)")
    length = int(manifest["splits"]["sequences"]["pushes_per_scene"])
    if not 1 <= steps <= length:
        raise ValueError(f"steps must lie in 1..{length} (the stored sequence length), got {steps}")
    wanted = tuple(dict.fromkeys((*SEQUENCE_FIELDS, *fields)))
    flat = {
        k: v.numpy()
        for k, v in load_split_arrays(data, "sequences", wanted, clean_only=False).items()
    }
    order = np.lexsort((flat["step"], flat["scene_index"]))
    grouped = {k: v[order].reshape(-1, length, *v.shape[1:]) for k, v in flat.items()}
    clean = (grouped["status"][:, :steps] == 0).all(1) & (grouped["n_objects"][:, 0] >= 2)
    keep = np.flatnonzero(clean)[:limit]
    if len(keep) == 0:
        raise ValueError(f"no clean sequence of {steps} pushes with 2 or more objects in {data}")
    return {k: v[keep, :steps] for k, v in grouped.items()}


def load_sequences(data: str | Path, steps: int, limit: int | None = None) -> PushSequences:
    """The clean sequences of the ``sequences`` split, cut to their first ``steps`` pushes
    (:func:`sequence_arrays`)."""
    grouped = sequence_arrays(data, steps, limit)

    def at(step: int) -> dict[str, Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(v[:, step])) for k, v in grouped.items()}

    first = at(0)
    return PushSequences(
        before=scenes_from_arrays(first, "before"),
        truth=[scenes_from_arrays(at(k), "after") for k in range(steps)],
        push_starts=[at(k)["push_start"].double() for k in range(steps)],
        push_directions=[at(k)["push_direction"].double() for k in range(steps)],
        clouds=first["cloud_before"].float(),
    )


def _gt_rows(steps: list[GTPrediction], truth: list[SceneBatch]) -> list[dict[str, Tensor]]:
    return [per_scene_metrics(s.final, t) for s, t in zip(steps, truth, strict=True)]


def _flow_rows(
    before: SceneBatch, recognised: SceneBatch, steps: list[GTPrediction], truth: list[SceneBatch]
) -> list[dict[str, Tensor]]:
    rows = []
    for step, true_after in zip(steps, truth, strict=True):
        final = step.final
        rows.append(
            {
                "flow_error": metrics.flow_error(
                    before,
                    true_after.positions,
                    true_after.quaternions,
                    recognised,
                    final.positions,
                    final.quaternions,
                ),
                "penetration_ratio": metrics.penetration_ratio(final),
            }
        )
    return rows


def _mean(values: Tensor) -> float:
    finite = values[~torch.isnan(values)]
    return float(finite.mean()) if len(finite) else float("nan")


def evaluate_multistep(
    data: str | Path,
    gt: GTPipeline,
    steps: int,
    r_path: RPipeline | None = None,
    limit: int | None = None,
) -> dict[str, Any]:
    """Errors after 1..``steps`` chained predictions, without and with repulsion.

    Returns:
        ``{"markdown": str, "json": {...}, "sequences": int}``. Per step k and mode: GT path
        position error (cm), box orientation error (°), penetration ratio (%) and, when
        ``r_path`` is given, the R path's flow error (cm) and penetration ratio (%). "no
        motion" (every object left where it was) is the scale.
    """
    seq = load_sequences(data, steps, limit)
    results: dict[str, list[dict[str, Tensor]]] = {
        "no motion": [per_scene_metrics(seq.before, t) for t in seq.truth]
    }
    for label, use in (("w/o repulsion", False), ("with repulsion", True)):
        rollout = gt.rollout(seq.before, seq.push_starts, seq.push_directions, TABLE_Z, use)
        results[f"GT {label}"] = _gt_rows(rollout, seq.truth)
    if r_path is not None:
        recognised = r_path.recognize(seq.clouds, TABLE_Z)
        for label, use in (("w/o repulsion", False), ("with repulsion", True)):
            rollout = gt.rollout(recognised, seq.push_starts, seq.push_directions, TABLE_Z, use)
            results[f"R {label}"] = _flow_rows(seq.before, recognised, rollout, seq.truth)
    table = {
        name: [{key: _mean(v) for key, v in row.items()} for row in rows]
        for name, rows in results.items()
    }
    # Where repulsion has something to do: sequences whose prediction without repulsion
    # penetrates (ratio > 1 %) at some step.
    penetrating = (
        torch.stack([row["penetration_ratio"] for row in results["GT w/o repulsion"]]).amax(0) > 1.0
    )
    last = {
        label: float(results[f"GT {label}"][-1]["position_error"][penetrating].mean())
        for label in ("w/o repulsion", "with repulsion")
    }
    subset = (
        f"Sequences whose prediction without repulsion penetrates (> 1 %) at some step: "
        f"{int(penetrating.sum())} of {len(penetrating)}; GT position error after step "
        f"{steps} there: {last['w/o repulsion']:.3f} cm without, {last['with repulsion']:.3f} "
        "cm with repulsion."
    )
    return {
        "markdown": multistep_markdown(table, steps) + "\n\n" + subset,
        "json": table | {"penetrating_subset": {"sequences": int(penetrating.sum()), **last}},
        "sequences": int(seq.before.num_scenes),
        "object_counts": {str(n): int((seq.object_counts == n).sum()) for n in (2, 3, 4)},
    }


_COLUMNS = (
    ("GT", "position_error", "position (cm)"),
    ("GT", "orientation_error", "yaw (°)"),
    ("GT", "penetration_ratio", "penetration (%)"),
    ("R", "flow_error", "R flow (cm)"),
    ("R", "penetration_ratio", "R penetration (%)"),
)


def multistep_markdown(table: dict[str, list[dict[str, float]]], steps: int) -> str:
    """One row per step k; per metric a "w/o → with repulsion" pair (and no motion for scale)."""
    columns = [c for c in _COLUMNS if f"{c[0]} w/o repulsion" in table]
    header = ["step k", "no motion position (cm)"]
    header += [f"{title} w/o / with" for _, _, title in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + " :---: |" * len(header)]
    for k in range(steps):
        cells = [str(k + 1), f"{table['no motion'][k]['position_error']:.3f}"]
        for path, key, _ in columns:
            without = table[f"{path} w/o repulsion"][k][key]
            with_ = table[f"{path} with repulsion"][k][key]
            cells.append(f"{without:.3f} / {with_:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
