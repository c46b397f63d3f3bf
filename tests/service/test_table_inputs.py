"""Inputs as robots send them, through the real service on the bundled models: ``table_z``
absent, given and given wrongly (GT and R path); a raw camera cloud with its table plane; a
cloud in millimetres. The scenes are real MuJoCo scenes and camera scans (``sqpd.client.sim``).
"""

from __future__ import annotations

from typing import Any

import httpx
import numpy as np
import pytest

from sqpd.client import codec
from sqpd.client.sim.camera import CloudConfig
from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.client.sim.world import TABLE_TOP
from sqpd.service.table_height import TABLE_TOLERANCE
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.helpers import ServiceProcess, post

pytestmark = [
    pytest.mark.skipif(
        not (BUNDLED_WEIGHTS / "recognition.json").exists(), reason="no bundled checkpoints"
    ),
    pytest.mark.timeout(300),
]
WRONG_BY = 0.24  # the case: the table given 24 cm below the objects


@pytest.fixture(scope="module")
def scene() -> dict[str, Any]:
    """One simulated 3-object push with the camera's raw scan (table included, labels kept)."""
    config = SceneConfig(n_objects=3, cloud=CloudConfig(n_points=20_000, remove_table=False))
    return simulate_scene(config, seed=5, split_code=2, scene_index=0)[0]


def _objects(record: dict[str, Any]) -> list[dict[str, Any]]:
    n = int(record["n_objects"])
    return [
        {
            "shape": {
                "size": record["sq_size"][i].tolist(),
                "exponents": record["sq_exponents"][i].tolist(),
            },
            "pose": {
                "position": record["positions_before"][i].tolist(),
                "orientation": record["quaternions_before"][i].tolist(),
            },
        }
        for i in range(n)
    ]


def _ask(service: ServiceProcess, operation: str, body: dict[str, Any]) -> tuple[int, Any]:
    with httpx.Client(timeout=120) as client:
        return post(client, f"{service.url}/v1/{operation}", body, codec.MSGPACK)


def _codes(answer: dict[str, Any]) -> list[str]:
    return [w["code"] for w in answer["warnings"]]


def test_gt_path_table_z_absent_given_and_wrong(
    service: ServiceProcess, scene: dict[str, Any]
) -> None:
    base = {
        "objects": _objects(scene),
        "push": {
            "start": scene["push_start"].tolist(),
            "direction": scene["push_direction"].tolist(),
        },
    }
    answers = {}
    for name, table in (("absent", None), ("given", TABLE_TOP), ("wrong", TABLE_TOP - WRONG_BY)):
        body = dict(base) if table is None else {**base, "table_z": table}
        status, answers[name] = _ask(service, "predict", body)
        assert status == 200, answers[name]
    absent, given, wrong = answers["absent"], answers["given"], answers["wrong"]
    assert _codes(absent) == ["table_z_inferred"]
    assert absent["table_z"] == pytest.approx(TABLE_TOP, abs=1e-3)
    assert _codes(given) == []
    assert given["table_z"] == TABLE_TOP
    for a, b in zip(absent["objects"], given["objects"], strict=True):
        np.testing.assert_allclose(
            a["pose_repulsed"]["position"], b["pose_repulsed"]["position"], atol=5e-4
        )
    assert _codes(wrong) == ["objects_above_table"]
    assert "0.24" in wrong["warnings"][0]["message"]
    below = {**base, "table_z": TABLE_TOP + 2 * TABLE_TOLERANCE}
    status, sunk = _ask(service, "predict", below)
    assert status == 200
    assert _codes(sunk) == ["objects_below_table"]


def _clouds(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The raw scan (table included) and the same scan without the table's points."""
    raw = record["cloud_before"]
    labels = record["labels_before"]
    assert 0.5 < float(np.mean(labels == 0)) < 0.99  # the scan is mostly table
    return raw, raw[labels > 0]


def test_a_cloud_with_its_table_gives_the_objects_of_the_cloud_without(
    service: ServiceProcess, scene: dict[str, Any]
) -> None:
    raw, clean = _clouds(scene)
    found = {}
    for name, cloud in (("raw", raw), ("clean", clean)):
        status, found[name] = _ask(service, "recognize", {"point_cloud": {"points": cloud}})
        assert status == 200, found[name]
        assert _codes(found[name]) == ["table_z_inferred"]
        assert found[name]["table_z"] == pytest.approx(TABLE_TOP, abs=0.004)
    assert "table plane" in found["raw"]["warnings"][0]["message"]
    with_table, without = found["raw"]["objects"], found["clean"]["objects"]
    assert len(with_table) == len(without) == int(scene["n_objects"])
    for a, b in zip(with_table, without, strict=True):
        np.testing.assert_allclose(a["pose"]["position"], b["pose"]["position"], atol=0.005)
        np.testing.assert_allclose(a["shape"]["size"], b["shape"]["size"], atol=0.005)


def test_r_path_warns_when_the_cloud_floats_above_the_given_table(
    service: ServiceProcess, scene: dict[str, Any]
) -> None:
    _, clean = _clouds(scene)
    body = {"point_cloud": {"points": clean}, "table_z": TABLE_TOP - WRONG_BY}
    status, answer = _ask(service, "recognize", body)
    assert status == 200, answer
    assert _codes(answer) == ["objects_above_table"]
    assert answer["table_z"] == pytest.approx(TABLE_TOP - WRONG_BY)


def test_a_cloud_in_millimetres_gets_the_units_422(
    service: ServiceProcess, scene: dict[str, Any]
) -> None:
    _, clean = _clouds(scene)
    status, answer = _ask(service, "recognize", {"point_cloud": {"points": clean * 1000}})
    assert status == 422, answer
    (detail,) = answer["error"]["details"]
    assert detail["field"] == "point_cloud.points"
    assert detail["rule"] == "points_units"
    assert "is the cloud in metres?" in detail["message"]


def test_a_workspace_crop_removes_the_clutter_around_the_scene(
    service: ServiceProcess, scene: dict[str, Any]
) -> None:
    raw, clean = _clouds(scene)
    rng = np.random.default_rng(0)
    wall = np.column_stack(  # a wall 1.5 m behind the table, 2 m tall
        [np.full(3000, 2.0), rng.uniform(-1, 1, 3000), rng.uniform(0.0, 2.0, 3000)]
    ).astype(np.float32)
    box = {"min": [0.1, -0.5, TABLE_TOP - 0.05], "max": [1.0, 0.5, 0.8]}
    found = {}
    for name, cloud in (("cropped", {"points": np.concatenate([raw, wall]), "crop": box}),
                        ("clean", {"points": clean})):  # fmt: skip
        status, found[name] = _ask(service, "recognize", {"point_cloud": cloud})
        assert status == 200, found[name]
    assert len(found["cropped"]["objects"]) == len(found["clean"]["objects"])
    for a, b in zip(found["cropped"]["objects"], found["clean"]["objects"], strict=True):
        np.testing.assert_allclose(a["pose"]["position"], b["pose"]["position"], atol=0.005)
    far = {"min": [5.0, 5.0, 5.0], "max": [6.0, 6.0, 6.0]}
    status, refused = _ask(service, "recognize", {"point_cloud": {"points": raw, "crop": far}})
    assert status == 422, refused
    assert [(d["field"], d["rule"]) for d in refused["error"]["details"]] == [
        ("point_cloud", "crop_empty")
    ]
