"""bench/repulsion.py's table (e), tilted objects, on one scene: settled and estimated tilts take
the compiled path, a tilt beyond the snap the torch one, and every answer leaves ≤ 1 mm on the
tilted shapes (plus the snap's 0.1 mm)."""

from __future__ import annotations

import torch

from bench.repulsion import (
    TILTS,
    Sizes,
    one_scene,
    run_ours,
    seed_for,
    tilt_section,
)
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene_builder import SceneSpec, random_scenes


def test_the_tilt_table_covers_both_paths() -> None:
    torch.set_num_threads(1)
    sizes = Sizes(scenes=1, repeats=1, loop_scenes=1, batches=(1,), batch_repeats=1)
    batch = random_scenes(1, SceneSpec(min_objects=4, max_objects=4), seed_for(4))
    upright = run_ours([one_scene(batch, 0)], RepulsionConfig(), 1)
    section = tilt_section(sizes, upright)
    rows = [
        [cell.strip() for cell in line.strip("|").split("|")] for line in section.splitlines()[2:]
    ]
    assert [float(row[0]) for row in rows] == [1e3 * t for t in TILTS]
    assert [row[2] for row in rows] == ["compiled 1/1", "compiled 1/1", "compiled 0/1"]
    assert all(float(row[6]) <= 1.1 for row in rows)  # depth left, mm, on the tilted shapes
    assert all(float(row[3]) > 0 for row in rows)
