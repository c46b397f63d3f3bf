"""The Zenoh client against the service process: queryables, error replies, stream mode."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import httpx
import pytest

from sqpd.client import SqpdError
from sqpd.client.schema import PredictResponse
from sqpd.client.zenoh_client import ZenohClient
from tests.client.conftest import Service
from tests.service.helpers import post, scene_objects
from tests.service.test_http import assert_close

pytestmark = pytest.mark.timeout(120)
PUSH = ((-0.2, 0.0, 0.02), (1.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def client(service: Service) -> Iterator[ZenohClient]:
    with ZenohClient([service.zenoh], timeout=20) as zc:
        yield zc


def test_repulse_over_zenoh_equals_http(service: Service, client: ZenohClient) -> None:
    objects = scene_objects(3, seed=11)
    answer = client.repulse(objects=objects)
    with httpx.Client(timeout=30) as http:
        _, direct = post(http, f"{service.url}/v1/repulse", {"objects": objects})
    assert_close(answer.model_dump(mode="json")["objects"], direct["objects"], tol=1e-6)


def test_predict_and_models_over_zenoh(client: ZenohClient) -> None:
    answer = client.predict(objects=scene_objects(2, seed=3, penetrating=False), push=PUSH)
    assert len(answer.objects) == 2
    assert "dynamics" in answer.models
    steps = client.rollout(objects=scene_objects(2, seed=3, penetrating=False), pushes=[PUSH] * 2)
    assert len(steps.steps) == 2
    assert "dynamics" in {m.name for m in client.models().models}


def test_error_replies_raise_sqpd_error_with_the_body(service: Service) -> None:
    with ZenohClient([service.zenoh], timeout=20, validate=False) as zc:
        with pytest.raises(SqpdError) as refused:
            zc.repulse({"objects": [], "extra": 1})
        assert refused.value.status == 422
        assert set(refused.value.fields) == {"objects", "extra"}
        # models over the queryable, no HTTP: the same list as GET /v1/models
        with httpx.Client(timeout=30) as http:
            listed = http.get(f"{service.url}/v1/models").json()
        assert zc.models().model_dump(mode="json") == listed


def test_stream_mode_publish_scene_and_subscribe(client: ZenohClient) -> None:
    got: list[tuple[str, PredictResponse | SqpdError]] = []
    arrived = threading.Event()

    def on_prediction(robot: str, answer: PredictResponse | SqpdError) -> None:
        got.append((robot, answer))
        arrived.set()

    objects = scene_objects(2, seed=4, penetrating=False)
    with client.subscribe_predictions("arm1", on_prediction):
        deadline = time.monotonic() + 20
        while not arrived.is_set() and time.monotonic() < deadline:
            client.publish_scene("arm1", objects=objects, push=PUSH)
            arrived.wait(1.0)
    assert got, "no prediction arrived"
    robot, answer = got[0]
    assert robot == "arm1"
    assert isinstance(answer, PredictResponse)
    assert len(answer.objects) == 2
