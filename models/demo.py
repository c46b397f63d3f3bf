"""``sqpd demo``: the bundled models against live MuJoCo pushes, and the repulsion alone.

``sqpd demo`` (the main job) simulates fresh scenes with the MuJoCo pushing simulator, predicts
every push with the bundled dynamics network (GT path: the true objects are given), with and
without repulsion, and prints the errors against the simulated truth in the Table 4.1 layout.
``sqpd demo --repulsion-only`` repulses seeded random penetrating scenes instead.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.models import metrics
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.evaluate import METRIC_VOXEL, per_scene_metrics
from sqpd.models.penetration import measure_penetration
from sqpd.models.pipeline import GTPipeline
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.training import SCENE_FIELDS, scenes_from_arrays

#: The bundled checkpoints.
WEIGHTS = Path(__file__).resolve().parent / "weights"


def _simulate(scenes: int, seed: int) -> dict[str, torch.Tensor]:
    """``scenes`` clean single pushes of 2–4 objects ("unknown" sizes, as the test split)."""
    records: list[dict[str, np.ndarray]] = []
    index = 0
    while len(records) < scenes:
        n_objects = 2 + index % 3
        cfg = SceneConfig(n_objects=n_objects, size_set="unknown")
        record = simulate_scene(cfg, seed, 9, index)[0]
        index += 1
        if int(record["status"]) == 0:
            records.append(record)
    fields = (*SCENE_FIELDS, "n_objects")
    return {f: torch.from_numpy(np.stack([r[f] for r in records])) for f in fields}  # fmt: skip


def run_gt_demo(scenes: int, seed: int, models: str | None, out: str | None) -> int:
    """Simulate, predict with the bundled models, print the Table 4.1-style comparison."""
    if scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {scenes}")
    folder = Path(models) if models is not None else WEIGHTS
    if not (folder / "dynamics.json").exists():
        raise FileNotFoundError(f"no dynamics checkpoint in {folder}")
    repulsion = RepulsionConfig()
    if (folder / "repulsion.json").exists():
        from sqpd.models.train_repulsion import load_repulsion_config

        repulsion = replace(repulsion, balance=load_repulsion_config(folder / "repulsion").balance)
    print(f"simulating {scenes} pushes in MuJoCo (seed {seed}) ...", flush=True)
    start = time.perf_counter()
    arrays = _simulate(scenes, seed)
    simulated = time.perf_counter() - start
    before = scenes_from_arrays(arrays, "before")
    truth = scenes_from_arrays(arrays, "after")
    pipeline = GTPipeline(load_dynamics(folder / "dynamics"), repulsion)
    start = time.perf_counter()
    step = pipeline.predict(before, arrays["push_start"], arrays["push_direction"], TABLE_Z)
    predicted_in = time.perf_counter() - start
    assert step.repulsed is not None
    rows = {
        "no motion": per_scene_metrics(before, truth),
        "w/o repulsion": per_scene_metrics(step.predicted, truth),
        "with repulsion": per_scene_metrics(step.repulsed, truth),
    }
    counts = before.mask.sum(-1)
    tables = [metrics.aggregate_by_object_count(v, counts) for v in rows.values()]
    print(metrics.to_markdown(tables, list(rows)))
    print(
        f"dynamics {folder / 'dynamics'}, beta {repulsion.balance:.3g}; simulation "
        f"{simulated:.1f} s, prediction + repulsion {1e3 * predicted_in / scenes:.1f} ms/scene; "
        f"penetration ratio on {1e3 * METRIC_VOXEL:.0f} mm voxels"
    )
    if out is not None:
        Path(out).write_text(metrics.to_json(tables, list(rows)))
        print(f"wrote {out}")
    return 0


def run_repulsion_demo(scenes: int, objects: int, seed: int, out: str | None) -> int:
    """Build ``scenes`` random penetrating scenes of ``objects`` objects, repulse, report."""
    if scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {scenes}")
    if not 2 <= objects <= 16:
        raise ValueError(f"--objects must lie in 2..16, got {objects}")
    batch = random_scenes(scenes, SceneSpec(min_objects=objects, max_objects=objects), seed)
    config = RepulsionConfig()
    start = time.perf_counter()
    result = repulse(batch, config)
    elapsed = time.perf_counter() - start
    before = measure_penetration(batch, METRIC_VOXEL)
    after = measure_penetration(
        batch.with_poses(result.positions, result.quaternions), METRIC_VOXEL
    )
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
