"""``sqpd demo``: in-process on the bundled models, against a running service over HTTP and over
Zenoh, the PNGs, the JSON table and the rerun recording; the footprint outline's geometry."""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
from matplotlib import image

from sqpd.models import metrics
from sqpd.models.evaluation.figures import superquadric_outline
from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.service.cli import main
from sqpd.service.demo.figures import DPI, FIGURE_INCHES
from sqpd.service.demo.rerun import superquadric_mesh
from sqpd.service.demo.run import figure_path, scene_batch, simulate_scenes
from tests.service.conftest import Services
from tests.service.helpers import NearestObjectDynamics, metric

pytestmark = pytest.mark.timeout(300)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
WIDTH, HEIGHT = round(FIGURE_INCHES[0] * DPI), round(FIGURE_INCHES[1] * DPI)
METHODS = ("no motion", "w/o repulsion", "with repulsion")


def printed_table(text: str) -> dict[tuple[str, str], list[float]]:
    """(objects, method) → the three numbers of each row of the printed Table 4.1."""
    rows: dict[tuple[str, str], list[float]] = {}
    objects = ""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or cells[1] not in METHODS:
            continue
        objects = cells[0] or objects
        rows[objects, cells[1]] = [math.nan if c == "–" else float(c) for c in cells[2:]]
    return rows


def json_rows(path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["objects"], r["method"]): r for r in json.loads(path.read_text())["rows"]}


def check_png(path: Path) -> np.ndarray[Any, Any]:
    """The decoded PNG after checking its signature, header size and that it shows something."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (WIDTH, HEIGHT)
    pixels = np.asarray(image.imread(path))
    assert pixels.shape[:2] == (HEIGHT, WIDTH)
    rgb = pixels[..., :3]
    assert (rgb.min(axis=-1) < 0.9).mean() > 0.02, "the picture is (almost) blank"
    saturated = rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3
    assert saturated.sum() > 500, "no coloured object footprints"
    return pixels


# ------------------------------------------------------------------------------- geometry


@pytest.mark.parametrize(("e2", "yaw"), [(0.2, 0.0), (1.0, 0.7), (0.5, -2.1)])
def test_outline_lies_on_the_superquadric_footprint(e2: float, yaw: float) -> None:
    a1, a2, centre = 0.05, 0.02, (0.4, -0.1, 0.3)
    outline = superquadric_outline((a1, a2, 0.04), e2, centre, yaw, points=200)
    assert outline.shape == (201, 2)
    np.testing.assert_allclose(outline[0], outline[-1])
    c, s = math.cos(yaw), math.sin(yaw)
    local = (outline - np.array(centre[:2])) @ np.array([[c, -s], [s, c]])
    implicit = np.abs(local[:, 0] / a1) ** (2 / e2) + np.abs(local[:, 1] / a2) ** (2 / e2)
    np.testing.assert_allclose(implicit, 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(local).max(axis=0), (a1, a2), rtol=1e-9)
    # The closed curve goes once around the centre: its area is the superellipse's,
    # 4 a1 a2 Γ(1 + e2/2)² / Γ(1 + e2).
    x, y = local[:, 0], local[:, 1]
    area = 0.5 * abs(float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1])))
    exact = 4 * a1 * a2 * math.gamma(1 + e2 / 2) ** 2 / math.gamma(1 + e2)
    assert area == pytest.approx(exact, rel=2e-2)
    if e2 == 0.2:  # nearly a box: corners nearly reach (a1, a2)
        assert (np.abs(local[:, 0]) > 0.85 * a1).any()
        assert (np.abs(local[:, 0] * local[:, 1]) > 0.7 * a1 * a2).any()


def test_superquadric_mesh_spans_the_half_lengths() -> None:
    vertices, triangles = superquadric_mesh((0.05, 0.02, 0.04), (0.2, 1.0), rings=8, segments=16)
    assert vertices.shape == (9 * 16, 3)
    assert triangles.shape == (2 * 8 * 16, 3)
    assert int(triangles.max()) == len(vertices) - 1
    np.testing.assert_allclose(np.abs(vertices).max(axis=0), (0.05, 0.02, 0.04), rtol=1e-6)


# --------------------------------------------------------------------------- in-process


@pytest.mark.slow
def test_in_process_demo_prints_the_table_and_writes_a_png_per_scene(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, table = tmp_path / "figures", tmp_path / "table.json"
    assert main(["demo", "--scenes", "2", "--out", str(out), "--json", str(table)]) == 0
    printed = capsys.readouterr().out
    assert "service: in-process service http://127.0.0.1:" in printed
    assert "beta " in printed  # the bundled repulsion checkpoint's learned balance
    rows = printed_table(printed)
    assert {m for _, m in rows} == set(METHODS)
    stored = json_rows(table)
    for (objects, method), numbers in rows.items():
        entry = stored[objects, method]
        keys = ("position_error", "orientation_error", "penetration_ratio")
        for key, number in zip(keys, numbers, strict=True):
            value = math.nan if entry[key] is None else entry[key]
            assert number == pytest.approx(value, abs=6e-4, nan_ok=True)
    total = {m: stored["Total", m] for m in METHODS}
    # The bundled network predicts these pushes far better than leaving everything in place.
    assert total["w/o repulsion"]["position_error"] < 0.5 * total["no motion"]["position_error"]
    assert (
        total["with repulsion"]["penetration_ratio"]
        <= total["w/o repulsion"]["penetration_ratio"] + 1e-9
    )
    pngs = sorted(out.glob("*.png"))
    assert pngs == [figure_path(out, 0), figure_path(out, 1)]
    first, second = (check_png(p) for p in pngs)
    assert not np.array_equal(first, second), "both scenes drew the same picture"


# ----------------------------------------------------------------- against running services


def predict_count(url: str, transport: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    labels = f'operation="predict",status="200",transport="{transport}"'
    return metric(text, "sqpd_requests_total", labels)


def nearest_object_rows(count: int, seed: int) -> dict[str, metrics.MetricTable]:
    """Table 4.1 of ``count`` demo scenes computed here, with the test double the service B
    runs (the object nearest the pusher moves 0.10 m along the push) as the prediction."""
    scenes = simulate_scenes(count, seed)
    before, truth = scene_batch(scenes, "before"), scene_batch(scenes, "truth")
    start = torch.from_numpy(np.stack([s.push_start for s in scenes]))
    direction = torch.from_numpy(np.stack([s.push_direction for s in scenes]))
    positions, quaternions = NearestObjectDynamics().predict(
        before, start, direction, torch.zeros(count)
    )
    counts = truth.mask.sum(-1)
    return {
        "no motion": metrics.aggregate_by_object_count(per_scene_metrics(before, truth), counts),
        "w/o repulsion": metrics.aggregate_by_object_count(
            per_scene_metrics(before.with_poses(positions, quaternions), truth), counts
        ),
    }


def test_demo_against_a_running_service_over_http(
    services: Services, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = predict_count(services.b.url, "http")
    table = tmp_path / "table.json"
    # Seed 6: the test double's prediction penetrates in two of the three scenes.
    argv = ["demo", "--scenes", "3", "--seed", "6", "--url", services.b.url,
            "--out", str(tmp_path), "--json", str(table)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "starting the service in this process" not in printed
    assert f"running service {services.b.url}" in printed
    assert "dynamics test-nearest-0" in printed
    assert predict_count(services.b.url, "http") - before == 3
    stored = json_rows(table)
    expected = nearest_object_rows(3, seed=6)
    for method, table_rows in expected.items():
        for row in table_rows.rows:
            for key, value in row.values.items():
                got = stored[row.label, method][key]
                got = math.nan if got is None else got
                # The service computes in float32: voxel counts may differ by a few voxels.
                rel = 1e-2 if key == "penetration_ratio" else 1e-4
                assert got == pytest.approx(value, rel=rel, abs=1e-5, nan_ok=True), (
                    row.label, method, key,
                )  # fmt: skip
    total = {m: stored["Total", m] for m in METHODS}
    assert total["w/o repulsion"]["penetration_ratio"] > 5.0
    assert (
        total["with repulsion"]["penetration_ratio"]
        < 0.5 * total["w/o repulsion"]["penetration_ratio"]
    )
    assert len(list(tmp_path.glob("sqpd_demo_scene_*.png"))) == 3


def test_demo_over_zenoh_through_a_router(
    services: Services, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = predict_count(services.b.url, "zenoh")
    argv = ["demo", "--scenes", "2", "--zenoh-connect", services.router, "--zenoh-mode",
            "client", "--zenoh-prefix", "robots/sqpd", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"Zenoh client {services.router} (robots/sqpd)" in printed
    assert predict_count(services.b.url, "zenoh") - before == 2
    assert set(printed_table(printed)) >= {("Total", m) for m in METHODS}
    check_png(figure_path(tmp_path, 1))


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


# ------------------------------------------------------------------------------- errors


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


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--out", "results.json"], "--json results.json"),
        (["--url", "http://127.0.0.1:9", "--models", "."], "in-process service only"),
        (["--models", "/nonexistent"], "no dynamics checkpoint"),
        (["--scenes", "0"], "--scenes must be >= 1"),
    ],
)
def test_contradictory_options_are_refused(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["demo", *argv]) == 2
    assert message in capsys.readouterr().err


def test_url_and_zenoh_exclude_each_other(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["demo", "--url", "http://127.0.0.1:9", "--zenoh-connect", "tcp/127.0.0.1:7447"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_unreachable_service_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["demo", "--scenes", "1", "--url", "http://127.0.0.1:9", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "http://127.0.0.1:9" in err
    assert "connection_error" in err
