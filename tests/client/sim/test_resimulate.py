"""Re-simulating recorded pushes: with the friction known the outcome comes back, with other
friction it does not, and the draws depend on the seed and record only."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.episode import SceneConfig
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.client.sim.objects import MaterialRanges
from sqpd.client.sim.resimulate import RESIMULATION_FIELDS, ResimulationConfig, resimulate

FRICTION = 0.4


@pytest.fixture(scope="module")
def records(tmp_path_factory: pytest.TempPathFactory) -> dict[str, NDArray[Any]]:
    """Six clean pushes of 1-3 objects whose friction is known: every object has 0.4."""
    out = tmp_path_factory.mktemp("resim")
    scene = SceneConfig(n_objects=1, materials=MaterialRanges(friction=(FRICTION, FRICTION)))
    generate(GenerateConfig(out=out, seed=2, train=0, val=0, test=8, object_counts=(1, 2, 3),
                            scene=scene, progress=False))  # fmt: skip
    manifest = fmt.read_manifest(out)
    shard = fmt.read_shard(out / manifest["splits"]["test"]["shards"][0]["file"])
    ok = np.asarray(shard["status"]) == 0
    return {k: np.asarray(shard[k])[ok][:6] for k in fmt.RECORD_FIELDS}


def _errors(records: dict[str, NDArray[Any]], positions: NDArray[np.float64]) -> NDArray[Any]:
    """Each push's largest object position error (m)."""
    mask = np.arange(positions.shape[1]) < records["n_objects"][:, None]
    moved = np.linalg.norm(positions - records["positions_after"], axis=-1)
    return np.asarray(np.where(mask, moved, 0.0).max(axis=1))


def test_known_friction_reproduces_most_outcomes(records: dict[str, NDArray[Any]]) -> None:
    # Not every push: a push through a cylinder's centre is an unstable equilibrium, and the
    # recorded start state lacks the settled scene's residual velocities (< 2 mm/s), so a few
    # pushes end centimetres apart even with every parameter known. That is part of the floor.
    known = ResimulationConfig(draws=1, materials=MaterialRanges(friction=(FRICTION, FRICTION)))
    positions, quaternions = resimulate(records, known)
    close = _errors(records, positions) < 0.001
    assert np.mean(close) >= 0.5
    mask = np.arange(positions.shape[1]) < records["n_objects"][:, None]
    dot = np.abs((quaternions * records["quaternions_after"]).sum(-1))[mask & close[:, None]]
    assert dot.min() > np.cos(np.deg2rad(1.0) / 2)
    # Padded slots keep the padding pose.
    assert np.all(quaternions[~mask] == np.array([0.0, 0.0, 0.0, 1.0]))


def test_other_friction_changes_the_outcome(records: dict[str, NDArray[Any]]) -> None:
    grippy = ResimulationConfig(draws=1, materials=MaterialRanges(friction=(0.8, 0.8)))
    positions, _ = resimulate(records, grippy)
    assert np.median(_errors(records, positions)) > 0.003


def test_draws_do_not_depend_on_workers_or_chunks(records: dict[str, NDArray[Any]]) -> None:
    config = ResimulationConfig(draws=2, seed=3)
    one = resimulate(records, config, chunk=6)
    two = resimulate(records, ResimulationConfig(draws=2, seed=3, workers=2), chunk=2)
    assert np.array_equal(one[0], two[0])
    assert np.array_equal(one[1], two[1])
    other = resimulate(records, ResimulationConfig(draws=2, seed=4), chunk=6)
    assert not np.array_equal(one[0], other[0])


def test_missing_fields_and_bad_settings_fail_clearly(
    records: dict[str, NDArray[Any]], tmp_path: Path
) -> None:
    partial = {k: v for k, v in records.items() if k != "push_start"}
    with pytest.raises(ValueError, match="push_start"):
        resimulate(partial, ResimulationConfig())
    with pytest.raises(ValueError, match="draws"):
        ResimulationConfig(draws=0)
    assert set(RESIMULATION_FIELDS) <= set(fmt.RECORD_FIELDS)
