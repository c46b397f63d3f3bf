"""Packed placements (``sqpd data generate --packed``): objects in contact, measured by MuJoCo."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.client.sim.generate import GenerateConfig
from sqpd.client.sim.objects import ObjectSpec
from sqpd.client.sim.task import PlacementConfig
from sqpd.client.sim.world import Physics, PhysicsParams
from sqpd.service.cli import main


def _nearest_gaps(rec: dict[str, NDArray[Any]], r: int) -> NDArray[np.float64]:
    """Each object's distance (m) to its nearest other object before the push, by MuJoCo's
    geometry distance on the stored poses (negative = penetration)."""
    n = int(rec["n_objects"][r])
    specs = [
        ObjectSpec("box" if k == 1 else "cylinder", tuple(d), 0.4, 700.0)
        for k, d in zip(rec["object_kind"][r][:n], rec["object_dims"][r][:n], strict=True)
    ]
    physics = Physics.build(specs, PhysicsParams())
    physics.set_poses(rec["positions_before"][r][:n], rec["quaternions_before"][r][:n])
    geoms = [int(g) for g in physics.object_geoms]
    gaps = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(n):
            if i != j:
                gaps[i, j] = mujoco.mj_geomDistance(
                    physics.model, physics.data, geoms[i], geoms[j], 0.05, None
                )
    out: NDArray[np.float64] = gaps.min(1)
    return out


def test_packed_scenes_touch_with_labels_and_scattered_ones_do_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "packed"
    rc = main(["data", "generate", str(out), "--packed", "--objects", "2,3,4,5,6", "--train",
               "0", "--val", "0", "--test", "5", "--sizes", "fresh", "--no-progress"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    manifest = fmt.read_manifest(out)
    assert manifest["settings"]["scene"]["placement"]["contact_gap"] == [0.0, 0.002]
    shard = fmt.read_shard(out / manifest["splits"]["test"]["shards"][0]["file"])
    rec = {k: np.asarray(v) for k, v in shard.items()}
    assert sorted(rec["n_objects"].tolist()) == [2, 3, 4, 5, 6]
    gaps = np.concatenate([_nearest_gaps(rec, r) for r in range(5)])
    print(f"packed nearest gaps (mm): {np.round(gaps * 1000, 2).tolist()}")
    assert gaps.min() > -0.0005  # no object placed into another
    assert gaps.max() < 0.0025  # every object touches another (settling moves them a little)
    for r in range(5):  # the usual labels: every object seen, labelled 1..n
        n = int(rec["n_objects"][r])
        seen = np.bincount(rec["labels_before"][r][rec["labels_before"][r] > 0], minlength=n + 1)
        assert len(seen) == n + 1
        assert (seen[1:] > 0).all()
    # The default placement keeps footprints 5 mm apart: the same measurement tells them apart.
    scattered = [simulate_scene(SceneConfig(n_objects=4, size_set="fresh"), 0, 2, i)[0]
                 for i in range(3)]  # fmt: skip
    spread = {k: np.stack([s[k] for s in scattered]) for k in scattered[0]}
    assert min(_nearest_gaps(spread, r).min() for r in range(3)) > 0.004


def test_packed_setting_is_stored_only_when_used(tmp_path: Path) -> None:
    default = GenerateConfig(out=tmp_path, progress=False).settings()
    assert "contact_gap" not in default["scene"]["placement"]  # old datasets still resume
    with pytest.raises(ValueError, match="contact gap"):
        PlacementConfig(contact_gap=(0.002, 0.001))
