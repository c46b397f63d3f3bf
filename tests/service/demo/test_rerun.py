"""``sqpd demo --rerun``: the recording of clouds, shapes and poses, the superquadric mesh it
logs, and the missing ``viz`` extra."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from sqpd.service.cli import main
from sqpd.service.demo.rerun import superquadric_mesh
from sqpd.service.demo.selection import simulate_scenes
from tests.service.conftest import Services

pytestmark = pytest.mark.timeout(300)


def test_superquadric_mesh_spans_the_half_lengths() -> None:
    vertices, triangles = superquadric_mesh((0.05, 0.02, 0.04), (0.2, 1.0), rings=8, segments=16)
    assert vertices.shape == (9 * 16, 3)
    assert triangles.shape == (2 * 8 * 16, 3)
    assert int(triangles.max()) == len(vertices) - 1
    np.testing.assert_allclose(np.abs(vertices).max(axis=0), (0.05, 0.02, 0.04), rtol=1e-6)


def test_rerun_recording_holds_clouds_shapes_and_poses_of_every_scene(
    services: Services, tmp_path: Path
) -> None:
    from rerun.chunk import RrdReader

    recording = tmp_path / "demo.rrd"
    argv = ["demo", "--scenes", "2", "--url", services.b.url, "--out", str(tmp_path),
            "--rerun", str(recording)]  # fmt: skip
    assert main(argv) == 0
    assert recording.stat().st_size > 10_000
    chunks = list(RrdReader(recording).stream())
    paths = {str(c.entity_path) for c in chunks}
    scenes = simulate_scenes(2, seed=0)
    expected = {"/world/cloud_before", "/world/cloud_after", "/world/push"}
    for stage in ("before", "predicted", "repulsed", "truth"):
        for i in range(max(s.num_objects for s in scenes)):
            expected |= {f"/world/{stage}/object_{i}", f"/world/{stage}/object_{i}/shape"}
    assert expected <= paths
    truth = [c for c in chunks if str(c.entity_path) == "/world/truth/object_0"]
    logged: dict[int, list[float]] = {}
    for chunk in truth:
        batch = chunk.to_record_batch()
        for scene, translation in zip(
            batch.column("scene").to_pylist(),
            batch.column("Transform3D:translation").to_pylist(),
            strict=True,
        ):
            logged[scene] = translation[0]
    assert sorted(logged) == [0, 1]
    for scene in scenes:
        np.testing.assert_allclose(logged[scene.index], scene.truth.positions[0], atol=1e-6)


def test_rerun_without_the_extra_fails_before_any_work(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    argv = ["demo", "--scenes", "1", "--url", "http://127.0.0.1:9", "--out", str(tmp_path),
            "--rerun", str(tmp_path / "demo.rrd")]  # fmt: skip
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "pip install 'sqpd[viz]'" in captured.err
    assert "simulating" not in captured.out
    assert list(tmp_path.iterdir()) == []
