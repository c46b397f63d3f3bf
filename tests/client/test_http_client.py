"""The HTTP clients against a real service process on the bundled models, and retries against a
tiny local HTTP server that answers 503 before it answers 200."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import httpx
import numpy as np
import pytest

from sqpd.client import AsyncSqpdClient, RetryPolicy, SqpdClient, SqpdError, codec
from sqpd.client.schema import ModelsResponse, PredictResponse, RepulseRequest
from tests.client.conftest import Service
from tests.service.helpers import free_port, post, scene_objects
from tests.service.test_http import assert_close

pytestmark = pytest.mark.timeout(120)
PUSH = ((-0.2, 0.0, 0.02), (1.0, 0.0, 0.0))


def test_repulse_round_trip_equals_a_direct_http_call(service: Service) -> None:
    objects = scene_objects(3, seed=11)
    with SqpdClient(service.url) as client:
        answer = client.repulse(objects=objects)
        typed = client.repulse(RepulseRequest.model_validate({"objects": objects}))
    with httpx.Client(timeout=30) as http:
        status, direct = post(http, f"{service.url}/v1/repulse", {"objects": objects})
    assert status == 200
    for got in (answer, typed):
        dumped = got.model_dump(mode="json")
        assert_close(dumped["objects"], direct["objects"], tol=1e-6)
        assert dumped["repulsion"] == direct["repulsion"]


def test_predict_on_the_bundled_models_sync_async_json(service: Service) -> None:
    objects = scene_objects(2, seed=3, penetrating=False)
    with SqpdClient(service.url) as client:
        answer = client.predict(objects=objects, push=PUSH)
        models = client.models()
    assert isinstance(answer, PredictResponse)
    assert len(answer.objects) == 2
    assert answer.objects[0].pose_repulsed is not None
    assert "dynamics" in answer.models
    assert {m.name for m in models.models if m.loaded} >= {"dynamics"}

    async def run() -> PredictResponse:
        async with AsyncSqpdClient(service.url, media="json") as client:
            return await client.predict(objects=objects, push=PUSH, repulsion=False)

    plain = asyncio.run(run())
    assert plain.objects[0].pose_repulsed is None
    assert_close(
        [o.pose_predicted.model_dump() for o in plain.objects],
        [o.pose_predicted.model_dump() for o in answer.objects],
        tol=1e-5,
    )


def test_refused_requests_raise_sqpd_error_naming_the_field(service: Service) -> None:
    objects = scene_objects(2, seed=5)
    objects[0]["shape"]["size"][1] = -1.0
    with SqpdClient(service.url, validate=False) as client, pytest.raises(SqpdError) as refused:
        client.repulse({"objects": objects})
    err = refused.value
    assert err.status == 422
    assert err.code == "validation_error"
    assert "objects.0.shape.size.1" in err.fields
    assert err.body is not None
    assert err.body.error.status == 422
    assert "objects.0.shape.size.1" in str(err)
    # The service's own cap (max_points=1000), below the schema's: refused by the service.
    with SqpdClient(service.url) as client, pytest.raises(SqpdError) as capped:
        client.predict(point_cloud=np.zeros((1500, 3), np.float32), push=PUSH)
    assert capped.value.status == 422
    assert capped.value.details[0].rule == "too_many_points"
    assert capped.value.fields == ["point_cloud.points"]
    assert capped.value.attempts == 1
    # Checked by the client before sending.
    with SqpdClient(service.url) as client, pytest.raises(SqpdError) as local:
        client.repulse(objects=objects)
    assert local.value.status is None
    assert local.value.code == "client_validation_error"
    assert "objects.0.shape.size.1" in local.value.fields


# ------------------------------------------------------------------------------ retries


class _Flaky(BaseHTTPRequestHandler):
    """Answers 503 queue_full ``fail`` times, then a ModelsResponse."""

    fail = 2
    calls: list[dict[str, str]] = []  # noqa: RUF012 - reset per server

    def do_GET(self) -> None:
        type(self).calls.append({k.lower(): v for k, v in self.headers.items()})
        if len(self.calls) <= self.fail:
            body = json.dumps(
                {"error": {"status": 503, "code": "queue_full", "message": "overloaded"}}
            ).encode()
            self.send_response(503)
        else:
            body = codec.encode(ModelsResponse(models=[]), codec.MSGPACK)
            self.send_response(200)
        content = codec.JSON if self.calls and len(self.calls) <= self.fail else codec.MSGPACK
        self.send_header("content-type", content)
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture
def flaky() -> Iterator[tuple[str, type[_Flaky]]]:
    handler = type("Flaky", (_Flaky,), {"calls": [], "fail": 2})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", handler
    finally:
        server.shutdown()
        server.server_close()


def test_retry_on_503_with_backoff_and_jitter(flaky: tuple[str, type[_Flaky]]) -> None:
    url, handler = flaky
    sleeps: list[float] = []
    policy = RetryPolicy(attempts=4, base_delay=0.1, multiplier=2.0, jitter=0.5, seed=1)
    with SqpdClient(url, retry=policy, sleep=sleeps.append, token="s3cret") as client:
        answer = client.models()
    assert answer.models == []
    assert len(handler.calls) == 3
    assert all(c["authorization"] == "Bearer s3cret" for c in handler.calls)
    assert len(sleeps) == 2
    assert 0.05 <= sleeps[0] <= 0.1
    assert 0.1 <= sleeps[1] <= 0.2
    # The same seed gives the same delays.
    again = RetryPolicy(attempts=4, base_delay=0.1, multiplier=2.0, jitter=0.5, seed=1)
    assert [again.delay(0), again.delay(1)] == sleeps


def test_retries_are_bounded(flaky: tuple[str, type[_Flaky]]) -> None:
    url, handler = flaky
    handler.fail = 10
    sleeps: list[float] = []

    async def fake_sleep(seconds: float) -> None:
        sleeps.append(seconds)

    async def run() -> None:
        policy = RetryPolicy(attempts=3, seed=0)
        async with AsyncSqpdClient(url, retry=policy, sleep=fake_sleep) as client:
            await client.models()

    with pytest.raises(SqpdError) as exhausted:
        asyncio.run(run())
    assert exhausted.value.status == 503
    assert exhausted.value.code == "queue_full"
    assert exhausted.value.attempts == 3
    assert len(handler.calls) == 3
    assert len(sleeps) == 2


def test_connection_errors_are_retried_then_raised() -> None:
    sleeps: list[float] = []
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens
    policy = RetryPolicy(attempts=3, seed=0)
    with (
        SqpdClient(url, retry=policy, sleep=sleeps.append) as client,
        pytest.raises(SqpdError) as failed,
    ):
        client.repulse(objects=scene_objects(2, seed=1))
    assert failed.value.code == "connection_error"
    assert failed.value.status is None
    assert failed.value.attempts == 3
    assert len(sleeps) == 2
    assert isinstance(failed.value.__cause__, httpx.ConnectError)
