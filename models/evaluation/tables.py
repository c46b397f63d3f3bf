"""Metric tables in the layout of the thesis's Tables 4.1–4.3 (§4.2, §4.3).

:func:`aggregate_by_object_count` groups per-scene metrics (from :mod:`sqpd.models.metrics`) by
object count (2, 3, 4, Total) into a :class:`MetricTable`; :func:`to_markdown` and
:func:`to_json` write the tables of several methods (one per method) in the layout of Table 4.1.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

#: Table 4.1 columns: (metric key, header).
TABLE_4_1_COLUMNS: tuple[tuple[str, str], ...] = (
    ("position_error", "Position error (cm)"),
    ("orientation_error", "Orientation error (°)"),
    ("penetration_ratio", "Penetration ratio (%)"),
)

#: The dynamics tables: Table 4.1's columns with the position error split between the pushed
#: object and the others.
DYNAMICS_COLUMNS: tuple[tuple[str, str], ...] = (
    ("position_error", "Position error (cm)"),
    ("pushed_position_error", "pushed (cm)"),
    ("others_position_error", "others (cm)"),
    ("orientation_error", "Orientation error (°)"),
    ("penetration_ratio", "Penetration ratio (%)"),
)

#: A row of a table: one object count, or a group of them (written "5–6").
CountGroup = int | tuple[int, ...]

#: Table 4.2 / 4.3 columns (R-SQPD-Net): flow error instead of pose errors.
TABLE_4_2_COLUMNS: tuple[tuple[str, str], ...] = (
    ("flow_error", "Flow error (cm)"),
    ("penetration_ratio", "Penetration ratio (%)"),
)

#: Method names of two tables: the prediction without, then with, repulsion.
DEFAULT_METHODS = ("w/o repulsion", "with repulsion")

Total = Literal["scenes", "groups"]


@dataclass(frozen=True)
class MetricRow:
    """One row of a metric table.

    Attributes:
        label: "2", "3", "4" (object count), "5–6" (a group of counts) or "Total".
        scenes: number of scenes in the row.
        values: metric key → mean over the row's scenes with a defined (non-NaN) value; NaN
            when there is none.
        defined: metric key → number of scenes the mean is over.
    """

    label: str
    scenes: int
    values: dict[str, float]
    defined: dict[str, int]


@dataclass(frozen=True)
class MetricTable:
    """Per-object-count rows of one method, in order 2, 3, 4, …, Total."""

    rows: tuple[MetricRow, ...]
    metrics: tuple[str, ...]

    def row(self, label: str) -> MetricRow:
        for r in self.rows:
            if r.label == label:
                return r
        raise KeyError(label)


def aggregate_by_object_count(
    per_scene: Mapping[str, Tensor],
    object_counts: Tensor,
    counts: Sequence[CountGroup] = (2, 3, 4),
    total: Total = "scenes",
) -> MetricTable:
    """Group per-scene metrics by the scenes' object counts, as in Table 4.1.

    Each row's value is the mean over its scenes of each metric, leaving out NaN (undefined,
    e.g. the orientation error of a scene without boxes). The Total row covers the scenes whose
    count is in ``counts`` (others are left out of every row):

    * ``total="scenes"`` (default): the mean over all those scenes, each scene weighing the
      same (not each object: a 4-object scene counts once, like a 2-object scene).
    * ``total="groups"``: the mean of the per-count rows.

    The two agree when the counts have equally many scenes, as in the thesis's test set: each
    Total in Tables 4.1–4.3 is, to rounding, the mean of its three per-count rows.

    Args:
        per_scene: metric key → (B,) per-scene values (e.g.
            :func:`~sqpd.models.metrics.scene_position_error`).
        object_counts: (B,) integer number of objects of each scene (``mask.sum(-1)``).
        counts: the object counts that get a row, in order; a tuple of counts is one row
            (labelled "5–6" for (5, 6)).
        total: how the Total row averages, see above.

    Returns:
        The table, rows in ``counts`` order then "Total".
    """
    if object_counts.ndim != 1:
        raise ValueError(f"object_counts must have shape (B,), got {tuple(object_counts.shape)}")
    if object_counts.is_floating_point() or object_counts.dtype == torch.bool:
        raise ValueError(f"object_counts must be an integer tensor, got {object_counts.dtype}")
    if not per_scene:
        raise ValueError("per_scene must hold at least one metric")
    groups = [(c,) if isinstance(c, int) else tuple(c) for c in counts]
    members = [c for g in groups for c in g]
    if len(set(members)) != len(members) or not groups or not all(groups):
        raise ValueError(f"counts must be distinct and non-empty, got {tuple(counts)}")
    if total not in ("scenes", "groups"):
        raise ValueError(f"total must be 'scenes' or 'groups', got {total!r}")
    b = object_counts.shape[0]
    values = {}
    for key, value in per_scene.items():
        if tuple(value.shape) != (b,):
            raise ValueError(f"per_scene[{key!r}] must have shape ({b},), got {tuple(value.shape)}")
        values[key] = value.detach().double()

    def row(label: str, selected: Tensor) -> MetricRow:
        means: dict[str, float] = {}
        defined: dict[str, int] = {}
        for key, value in values.items():
            ok = selected & ~torch.isnan(value)
            defined[key] = int(ok.sum())
            means[key] = float(value[ok].mean()) if defined[key] else math.nan
        return MetricRow(label, int(selected.sum()), means, defined)

    def label(group: tuple[int, ...]) -> str:
        return str(group[0]) if len(group) == 1 else f"{group[0]}–{group[-1]}"

    rows = [
        row(label(g), torch.isin(object_counts, torch.tensor(g, dtype=object_counts.dtype)))
        for g in groups
    ]
    in_table = torch.isin(object_counts, torch.tensor(members, dtype=object_counts.dtype))
    total_row = row("Total", in_table)
    if total == "groups":
        means = {}
        defined = {}
        for key in values:
            group = [r.values[key] for r in rows if not math.isnan(r.values[key])]
            means[key] = sum(group) / len(group) if group else math.nan
            defined[key] = total_row.defined[key]
        total_row = MetricRow("Total", total_row.scenes, means, defined)
    return MetricTable((*rows, total_row), tuple(values))


def _check_tables(tables: Sequence[MetricTable], methods: Sequence[str]) -> None:
    if len(tables) != len(methods) or not tables:
        raise ValueError(
            f"tables and methods must be non-empty and as many, got {len(tables)} and "
            f"{len(methods)}"
        )
    labels = [r.label for r in tables[0].rows]
    for t in tables[1:]:
        if [r.label for r in t.rows] != labels:
            raise ValueError("tables must have the same rows (object counts) in the same order")


def to_markdown(
    tables: Sequence[MetricTable],
    methods: Sequence[str] = DEFAULT_METHODS,
    columns: Sequence[tuple[str, str]] = TABLE_4_1_COLUMNS,
    digits: int = 3,
    bold_best: bool = False,
) -> str:
    """A markdown table in the layout of Table 4.1: one block of rows per object count.

    ``| Objects # | METHOD | Position error (cm) | Orientation error (°) | Penetration ratio (%) |``
    then, for each of 2, 3, 4, Total, one row per method, the count written on the first only.

    Args:
        tables: one table per method (from :func:`aggregate_by_object_count`).
        methods: the method names, as many as ``tables``.
        columns: (metric key, header) of each metric column (:data:`TABLE_4_2_COLUMNS` for the
            flow-error tables); a key missing from a table is an error.
        digits: decimals written; NaN is written as "–".
        bold_best: bold the strictly lowest written value of each block and column (the
            thesis's convention; ties are not bolded).

    Returns:
        The table, lines joined by "\\n", with a trailing newline.
    """
    _check_tables(tables, methods)
    for t in tables:
        for key, _ in columns:
            if key not in t.metrics:
                raise ValueError(f"columns name metric {key!r}, missing from a table")
    header = ["Objects #", "METHOD", *(h for _, h in columns)]
    lines = [
        "| " + " | ".join(header) + " |",
        "| " + " | ".join(":---:" for _ in header) + " |",
    ]
    for i, first in enumerate(tables[0].rows):
        cells = [[f"{t.rows[i].values[key]:.{digits}f}" for key, _ in columns] for t in tables]
        if bold_best and len(tables) > 1:
            for c in range(len(columns)):
                written = [float(cells[m][c]) for m in range(len(tables))]
                finite = [v for v in written if not math.isnan(v)]
                if finite and written.count(min(finite)) == 1:
                    best = written.index(min(finite))
                    cells[best][c] = f"**{cells[best][c]}**"
        for m, method in enumerate(methods):
            row = [c if c != "nan" else "–" for c in cells[m]]
            label = first.label if m == 0 else ""
            lines.append("| " + " | ".join([label, method, *row]) + " |")
    return "\n".join(lines) + "\n"


def to_json(tables: Sequence[MetricTable], methods: Sequence[str] = DEFAULT_METHODS) -> str:
    """The tables as JSON: ``{"rows": [{"objects", "method", "scenes", <metric>: value,
    "defined": {<metric>: count}}, ...]}``, block by block as in :func:`to_markdown`; NaN is
    written as null."""
    _check_tables(tables, methods)
    rows: list[dict[str, object]] = []
    for i in range(len(tables[0].rows)):
        for t, method in zip(tables, methods, strict=True):
            r = t.rows[i]
            entry: dict[str, object] = {"objects": r.label, "method": method, "scenes": r.scenes}
            for key, value in r.values.items():
                entry[key] = None if math.isnan(value) else value
            entry["defined"] = dict(r.defined)
            rows.append(entry)
    return json.dumps({"rows": rows}, indent=2, allow_nan=False, ensure_ascii=False)
