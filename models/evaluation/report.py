"""``models/EVALUATION.md`` and its JSON twin, assembled from sections.

Each ``sqpd eval`` run replaces the sections it computed (GT path, R path, multi-step, figures)
and keeps the others from the JSON file beside the Markdown, so the slow sections can be rerun
on their own. Every section records the command, date and machine that produced it; the
figures section holds image links (relative to the Markdown file) and captions.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import torch

#: Section key → heading, in report order.
SECTIONS = {
    "gt": "GT path (Table 4.1 layout)",
    "gt_many": "GT path on scenes of 5 and 6 objects (Table 4.1 layout)",
    "gt_fresh": "GT path on fresh sizes, 2–6 objects (Table 4.1 layout)",
    "gt_bullet": "GT path on scenes simulated by PyBullet, the second engine (Table 4.1 layout)",
    "ablation": "Dynamics ablation (validation split of fresh sizes)",
    "r_path": "R path by segmenter (Tables 4.2 and 4.3 layout)",
    "segmentation": "Segmentation of touching objects (after the push, packed placements)",
    "multistep": "Multi-step prediction (thesis §5.2.2)",
    "closed_loop": "Closed loop from the camera (5 pushes, re-observed after each)",
    "figures": "Figures (Figures 4.6 and 4.7 layout)",
    "plan": "Closed-loop push planning in MuJoCo (the scene re-perceived after every push)",
}


def machine(threads: int | None = None) -> str:
    """The platform, torch version and torch threads (``threads`` as requested; else torch's
    count now, which numba's thread pool can have changed)."""
    count = torch.get_num_threads() if threads is None else threads
    plural = "" if count == 1 else "s"
    return f"{platform.platform()}, torch {torch.__version__}, {count} torch thread{plural}"


def section(
    key: str,
    command: str,
    markdown: str,
    data: dict[str, Any],
    notes: str = "",
    threads: int | None = None,
) -> dict[str, Any]:
    """One report section: its table (Markdown and JSON), provenance (``threads``: the torch
    threads requested, see :func:`machine`) and a note above it."""
    if key not in SECTIONS:
        raise ValueError(f"section must be one of {sorted(SECTIONS)}, got {key!r}")
    return {
        "key": key,
        "command": command,
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine(threads),
        "notes": notes,
        "markdown": markdown,
        "json": data,
    }


def read_sections(out_markdown: Path) -> dict[str, dict[str, Any]]:
    """The sections stored beside ``out_markdown`` (none if absent or in the old layout)."""
    path = out_markdown.with_suffix(".json")
    if not path.exists():
        return {}
    stored = json.loads(path.read_text())
    sections: dict[str, dict[str, Any]] = stored.get("sections", {})
    return sections


def write_sections(out_markdown: Path, new: list[dict[str, Any]]) -> None:
    """Merge ``new`` sections into the stored ones and write the Markdown and JSON."""
    sections = read_sections(out_markdown) | {s["key"]: s for s in new}
    lines = ["# Evaluation of the bundled models", ""]
    lines += [
        "Each section names the command that produced it; `sqpd eval --sections KEY` reruns one.",
        "",
    ]
    for key, title in SECTIONS.items():
        if key not in sections:
            continue
        s = sections[key]
        lines += [
            f"## {title}",
            "",
            f"Produced by `{s['command']}` on {s['date']} ({s['machine']}).",
        ]
        if s["notes"]:
            lines += ["", s["notes"]]
        lines += ["", s["markdown"], ""]
    out_markdown.parent.mkdir(parents=True, exist_ok=True)
    out_markdown.write_text("\n".join(lines))
    out_markdown.with_suffix(".json").write_text(json.dumps({"sections": sections}, indent=1))
