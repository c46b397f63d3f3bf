"""The R path through the real service: recognize and predict from a point cloud.

The segmentation and recognition checkpoints here are real files written by the project's
checkpoint code, but their networks are untrained (small presets, seeded): the test checks the
plumbing and the contract (shapes, units, bounds, counts), not the recognition's accuracy.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from sqpd.client import codec
from sqpd.client.schema import EXPONENT_MAX, EXPONENT_MIN
from sqpd.models.checkpoints import save_point_network
from sqpd.models.nets.recognition import RecognitionConfig, RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationConfig, SegmentationNetwork
from sqpd.service.settings import Settings
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.helpers import ServiceProcess, free_port, post

pytestmark = pytest.mark.skipif(
    not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled dynamics checkpoint"
)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    folder: Path = tmp_path_factory.mktemp("r-path-models")
    for name in ("dynamics.json", "dynamics.safetensors"):
        shutil.copy(BUNDLED_WEIGHTS / name, folder / name)
    torch.manual_seed(0)
    save_point_network(folder / "segmentation", SegmentationNetwork(SegmentationConfig.small()))
    save_point_network(folder / "recognition", RecognitionNetwork(RecognitionConfig.small()))
    process = ServiceProcess(
        Settings(models_dir=folder, port=free_port(), zenoh_enabled=False)
    ).start()
    try:
        yield process.wait()
    finally:
        process.stop()


def _cloud(seed: int) -> np.ndarray:
    """Points on the tops and sides of two boxes standing on a table at z = 0 (metres)."""
    rng = np.random.default_rng(seed)
    boxes = []
    for centre in ((0.0, 0.0), (0.12, 0.02)):
        pts = rng.uniform(-1, 1, size=(600, 3)) * np.array([0.03, 0.03, 0.04])
        pts[:300, 2] = 0.04  # the top face
        pts[:, :2] += centre
        pts[:, 2] += 0.04
        boxes.append(pts)
    return np.concatenate(boxes).astype(np.float32)


def test_recognize_returns_bounded_upright_objects(service: ServiceProcess) -> None:
    body = {"point_cloud": {"points": _cloud(1)}, "table_z": 0.0}
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/recognize", body, codec.MSGPACK)
        models = client.get(f"{service.url}/v1/models").json()["models"]
    assert status == 200, answer
    objects = answer["objects"]
    assert 1 <= len(objects) <= 4
    assert sum(o["num_points"] for o in objects) <= 1200
    for obj in objects:
        size, exps = obj["shape"]["size"], obj["shape"]["exponents"]
        assert all(s > 0 for s in size)
        assert all(EXPONENT_MIN <= e <= EXPONENT_MAX for e in exps)
        qx, qy, _, _ = obj["pose"]["orientation"]
        assert abs(qx) < 1e-6
        assert abs(qy) < 1e-6  # upright: yaw only
        assert obj["pose"]["position"][2] == pytest.approx(size[2], abs=1e-5)  # on the table
    loaded = {m["name"]: m["loaded"] for m in models}
    assert loaded["segmentation"]
    assert loaded["recognition"]


def test_predict_from_a_point_cloud(service: ServiceProcess) -> None:
    body = {
        "point_cloud": {"points": _cloud(2)},
        "push": {"start": [-0.1, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]},
        "table_z": 0.0,
    }
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/predict", body, codec.MSGPACK)
    assert status == 200, answer
    assert len(answer["objects"]) >= 1
    for obj in answer["objects"]:
        assert obj["pose_predicted"] is not None
        assert obj["pose_repulsed"] is not None
    assert isinstance(answer["overlapping_before"], bool)


def test_segmentation_is_selectable_per_request(service: ServiceProcess) -> None:
    cloud = _cloud(3)  # two boxes 12 cm apart: clustering finds both, whatever the network says
    with httpx.Client(timeout=60) as client:
        counts = {}
        for name in ("euclidean", "learned", "refined"):
            body = {"point_cloud": {"points": cloud}, "table_z": 0.0, "segmentation": name}
            status, answer = post(client, f"{service.url}/v1/recognize", body, codec.MSGPACK)
            assert status == 200, answer
            counts[name] = sorted(o["num_points"] for o in answer["objects"])
        status, error = post(
            client,
            f"{service.url}/v1/recognize",
            {"point_cloud": {"points": cloud}, "segmentation": "kmeans"},
            codec.JSON,
        )
    assert len(counts["euclidean"]) == 2  # a few isolated inner points may be left out
    assert min(counts["euclidean"]) >= 550
    assert 1 <= len(counts["learned"]) <= 4
    assert status == 422
    assert error["error"]["details"][0]["field"] == "segmentation"


def test_predict_flags_objects_that_overlap_before_the_push(service: ServiceProcess) -> None:
    def box(x: float) -> dict[str, object]:
        return {
            "shape": {"size": [0.03, 0.03, 0.03], "exponents": [0.2, 0.2]},
            "pose": {"position": [x, 0.0, 0.03], "orientation": [0.0, 0.0, 0.0, 1.0]},
        }

    push = {"start": [-0.1, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}
    flags = []
    with httpx.Client(timeout=60) as client:
        for second in (0.1, 0.045):  # 4 cm apart; 1.5 cm into each other
            body = {"objects": [box(0.0), box(second)], "push": push, "table_z": 0.0}
            status, answer = post(client, f"{service.url}/v1/predict", body, codec.JSON)
            assert status == 200, answer
            flags.append(answer["overlapping_before"])
    assert flags == [False, True]


def test_a_cloud_at_the_point_cap_is_answered(service: ServiceProcess) -> None:
    rng = np.random.default_rng(4)
    inside = rng.uniform(-0.03, 0.03, (198_800, 3)) + np.array([0.0, 0.0, 0.04])
    cloud = np.concatenate([_cloud(5), inside])  # 200 000 points, the cap
    body = {"point_cloud": {"points": cloud.astype(np.float32)}, "table_z": 0.0}
    with httpx.Client(timeout=120) as client:
        for name in ("euclidean", "learned"):
            status, answer = post(
                client,
                f"{service.url}/v1/recognize",
                body | {"segmentation": name},
                codec.MSGPACK,
            )
            assert status == 200, answer
            assert 1 <= len(answer["objects"]) <= 16
            assert sum(o["num_points"] for o in answer["objects"]) <= len(cloud)


def test_the_client_passes_the_segmentation(service: ServiceProcess) -> None:
    from sqpd.client.http import SqpdClient, SqpdError

    with SqpdClient(service.url, timeout=60) as client:
        answer = client.recognize(point_cloud=_cloud(3), table_z=0.0, segmentation="euclidean")
        assert len(answer.objects) == 2
        predicted = client.predict(
            point_cloud=_cloud(3), push=([-0.1, 0.0, 0.02], [1.0, 0.0, 0.0]), table_z=0.0,
            segmentation="euclidean",
        )  # fmt: skip
        assert len(predicted.objects) == 2
        assert predicted.overlapping_before is False
        with pytest.raises(SqpdError) as refused:
            client.recognize(point_cloud=_cloud(3), segmentation="kmeans")  # type: ignore[arg-type]
    assert "segmentation" in str(refused.value)  # checked before sending, naming the field
    assert refused.value.status is None
