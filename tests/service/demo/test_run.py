"""``sqpd demo``: in-process on the bundled models, against a running service over HTTP and over
Zenoh, the PNGs (with their legend) and the JSON table, the rows marked worse than no motion, the
pushes chosen to meet a neighbour; contradictory options and an unreachable service."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch

from sqpd.models.evaluation.gt_path import per_scene_metrics
from sqpd.models.evaluation.tables import MetricTable, aggregate_by_object_count
from sqpd.service.cli import main
from sqpd.service.demo.figures import ABBREVIATIONS, DPI, FIGURE_INCHES, LEGEND, scene_figure
from sqpd.service.demo.run import WORSE, figure_path, scene_batch
from sqpd.service.demo.scene import DemoScene, Poses
from sqpd.service.demo.selection import STEP, contact_travel, meets_neighbour, simulate_scenes
from tests.helpers import assert_png
from tests.service.conftest import Services
from tests.service.helpers import NearestObjectDynamics, metric

pytestmark = pytest.mark.timeout(300)

SIZE = round(FIGURE_INCHES[0] * DPI), round(FIGURE_INCHES[1] * DPI)  # (width, height) pixels
METHODS = ("no motion", "w/o repulsion", "with repulsion")


def printed_table(text: str) -> dict[tuple[str, str], list[float]]:
    """(objects, method) → the three numbers of each row of the printed Table 4.1."""
    return {key: numbers for key, (numbers, _) in printed_rows(text).items()}


def printed_rows(text: str) -> dict[tuple[str, str], tuple[list[float], str]]:
    """(objects, method) → the three numbers of each row and its note (after the last "|")."""
    rows: dict[tuple[str, str], tuple[list[float], str]] = {}
    objects = ""
    for line in text.splitlines():
        table, _, note = line.strip().rpartition("|")
        cells = [c.strip() for c in table.strip("|").split("|")]
        if len(cells) != 5 or cells[1] not in METHODS:
            continue
        objects = cells[0] or objects
        numbers = [math.nan if c == "–" else float(c) for c in cells[2:]]
        rows[objects, cells[1]] = (numbers, note.strip())
    return rows


def assert_marked_worse_than_no_motion(text: str) -> int:
    """Each prediction row's note says where its error is above the "no motion" row's; the
    number of marked rows."""
    rows = printed_rows(text)
    marked = 0
    for (objects, method), (numbers, note) in rows.items():
        baseline = rows[objects, "no motion"][0]
        compared = zip(("position", "orientation"), numbers[:2], baseline[:2], strict=True)
        worse = [name for name, value, base in compared if value > base]
        if method == "no motion" or not worse:
            assert note == "", (objects, method, note)
        else:
            assert note == f"{WORSE} {', '.join(worse)}", (objects, method, note)
            marked += 1
    assert (f"{WORSE} X:" in text) == (marked > 0)
    return marked


def json_rows(path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    return {(r["objects"], r["method"]): r for r in json.loads(path.read_text())["rows"]}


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
    assert "2 of 2 pushes make the pushed object meet a neighbour" in printed
    rows = printed_table(printed)
    assert {m for _, m in rows} == set(METHODS)
    assert_marked_worse_than_no_motion(printed)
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
    first, second = (assert_png(p, SIZE, coloured=500) for p in pngs)
    assert not np.array_equal(first, second), "both scenes drew the same picture"


# ---------------------------------------------------------------- scenes and pictures


def test_most_pushes_meet_a_neighbour_and_the_choice_is_seeded() -> None:
    scenes = simulate_scenes(6, seed=0)
    assert [s.num_objects for s in scenes] == [2, 3, 4, 2, 3, 4]
    assert [s.index for s in scenes] == list(range(6))
    assert sum(meets_neighbour(s) for s in scenes) >= 5
    again = simulate_scenes(6, seed=0)
    for first, second in zip(scenes, again, strict=True):
        np.testing.assert_array_equal(first.truth.positions, second.truth.positions)
    other = simulate_scenes(2, seed=1)
    assert not np.array_equal(other[0].before.positions, scenes[0].before.positions)


def two_boxes(gap: float) -> DemoScene:
    """Two 4 cm boxes on the x axis, ``gap`` apart; the first pushed along +x."""
    up = np.array([[0.0, 0.0, 0.0, 1.0]] * 2)
    poses = Poses(np.array([[0.0, 0.0, 0.02], [0.04 + gap, 0.0, 0.02]]), up)
    none = np.zeros((0, 3), dtype=np.float32)
    return DemoScene(
        index=0, sizes=np.full((2, 3), 0.02), exponents=np.full((2, 2), 0.2), before=poses,
        truth=poses, push_start=np.array([-0.04, 0.0, 0.02]),
        push_direction=np.array([1.0, 0.0, 0.0]), pushed=0, cloud_before=none,
        labels_before=np.zeros(0, dtype=np.int8), cloud_after=none,
        labels_after=np.zeros(0, dtype=np.int8),
    )  # fmt: skip


def test_contact_travel_slides_the_pushed_footprint_along_the_push() -> None:
    assert contact_travel(two_boxes(0.02)) == pytest.approx(0.02, abs=STEP + 1e-9)
    assert meets_neighbour(two_boxes(0.02))
    assert contact_travel(two_boxes(0.05)) == math.inf
    away = replace(two_boxes(0.01), push_direction=np.array([-1.0, 0.0, 0.0]))
    assert contact_travel(away) == math.inf


def test_each_picture_has_a_legend_and_marks_the_pushed_object() -> None:
    scene = simulate_scenes(1, seed=0)[0]
    scene = replace(scene, predicted=scene.before, repulsed=scene.truth)
    figure = scene_figure(scene, ("a", "b", "c", "d"))
    (legend,) = figure.legends
    assert [t.get_text() for t in legend.get_texts()] == list(LEGEND)
    assert any("dashed" in t for t in LEGEND)
    assert any("dotted" in t for t in LEGEND)
    assert any("x axis" in t for t in LEGEND)
    notes = [t.get_text() for t in figure.texts]
    assert ABBREVIATIONS in notes
    assert "pen.: penetration ratio, %" in ABBREVIATIONS
    stages = (scene.before, scene.before, scene.truth, scene.truth)
    for ax, poses in zip(figure.axes, stages, strict=True):
        stars = [line for line in ax.get_lines() if line.get_marker() == "*"]
        assert len(stars) == 1
        np.testing.assert_allclose(
            np.asarray(stars[0].get_xydata())[0], poses.positions[scene.pushed, :2]
        )


# ----------------------------------------------------------------- against running services


def predict_count(url: str, transport: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    labels = f'operation="predict",status="200",transport="{transport}"'
    return metric(text, "sqpd_requests_total", labels)


def nearest_object_rows(count: int, seed: int) -> dict[str, MetricTable]:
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
        "no motion": aggregate_by_object_count(per_scene_metrics(before, truth), counts),
        "w/o repulsion": aggregate_by_object_count(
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
    pngs = sorted(tmp_path.glob("sqpd_demo_scene_*.png"))
    assert pngs == [figure_path(tmp_path, i) for i in range(3)]
    # The double moves the nearest object the whole 0.10 m: worse than no motion somewhere.
    assert assert_marked_worse_than_no_motion(printed) > 0


def test_the_pictures_go_to_sqpd_demo_by_default(
    services: Services, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["demo", "--scenes", "1", "--url", services.b.url]) == 0
    assert sorted(tmp_path.iterdir()) == [tmp_path / "sqpd_demo"]
    assert_png(figure_path(tmp_path / "sqpd_demo", 0), SIZE, coloured=500)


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
    assert_png(figure_path(tmp_path, 1), SIZE, coloured=500)


# ------------------------------------------------------------------------------- errors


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
