"""``sqpd demo --repulsion-only``: the repulsion module alone on random penetrating scenes.

It repulses seeded random scenes (no network, no simulator, no service) and prints the
penetration before and after. The main demo, live MuJoCo pushes predicted through the service,
is :mod:`sqpd.service.demo.run` (this one runs the pipeline in-process, without the service).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene_builder import SceneSpec, random_scenes


def run_repulsion_demo(scenes: int, objects: int, seed: int, out: str | None) -> int:
    """Build ``scenes`` random penetrating scenes of ``objects`` objects, repulse, report."""
    if scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {scenes}")
    if not 2 <= objects <= 16:
        raise ValueError(f"--objects must lie in 2..16, got {objects}")
    batch = random_scenes(scenes, SceneSpec(min_objects=objects, max_objects=objects), seed)
    config = RepulsionConfig()
    start = time.perf_counter()
    step = GTPipeline(None, config).repulse(batch)
    elapsed = time.perf_counter() - start
    result, before, after = step.result, step.penetration_before, step.penetration_repulsed
    ratio_before = 100 * before.scene_ratio(batch.mask)
    ratio_after = 100 * after.scene_ratio(batch.mask)
    moved = result.displacement[..., :2].norm(dim=-1)
    print(f"{scenes} scenes x {objects} objects, seed {seed}, {config}")
    print("| | penetration ratio (%) | deepest penetration (cm) |")
    print("|---|---|---|")
    print(f"| before | {ratio_before.mean():.3f} | {100 * before.scene_max_depth().mean():.3f} |")
    print(f"| after  | {ratio_after.mean():.3f} | {100 * after.scene_max_depth().mean():.3f} |")
    print(
        f"converged {int(result.converged.sum())}/{scenes}, iterations mean "
        f"{result.iterations.float().mean():.1f} max {int(result.iterations.max())}, "
        f"mean translation per object {100 * moved[batch.mask].mean():.3f} cm, "
        f"{1e3 * elapsed / scenes:.2f} ms per scene ({torch.get_num_threads()} threads)"
    )
    if out is not None:
        rows = [
            {
                "ratio_before_percent": float(ratio_before[s]),
                "ratio_after_percent": float(ratio_after[s]),
                "iterations": int(result.iterations[s]),
                "converged": bool(result.converged[s]),
                "displacement": result.displacement[s][batch.mask[s]].tolist(),
            }
            for s in range(scenes)
        ]
        Path(out).write_text(json.dumps(rows, indent=1))
    return 0
