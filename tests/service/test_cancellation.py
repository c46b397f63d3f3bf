"""Running work stops at its deadline, against a service process on the bundled models: a rollout
and a predict on 16 piled cubes (within the work budget, seconds of voxel work per push) are cut
at the 2 s request deadline over HTTP, a Zenoh query and the Zenoh stream; they get the 504
``timeout`` body naming the deadline, probes answer within a second throughout, and the worker
is free at once afterwards and gives the same answers as before. A request cut in a batch leaves
its batch-mates' refusals and answers as they are."""

from __future__ import annotations

import concurrent.futures
import queue
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from sqpd.client import codec
from sqpd.client.schema import PredictRequest, RolloutRequest, RolloutResponse
from sqpd.models.deadline import Cancelled, Deadline
from sqpd.service.core import ModelCore
from sqpd.service.errors import RequestError
from sqpd.service.settings import Settings
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.helpers import (
    ServiceProcess,
    free_port,
    metric,
    post,
    scene_objects,
    zenoh_call,
    zenoh_session,
)
from tests.service.hostile import PUSH, cluster_cloud, pile

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(
        not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled checkpoints"
    ),
]

TIMEOUT_S = 2.0
#: A loaded 2-core machine: the work stops at the next iteration after the deadline (up to
#: ~0.9 s for this pile here), and the answer travels back.
SLACK_S = 1.5
#: Uncut, the first push alone takes ~5 s of voxel iterations on the 2-core test machine.
LONG_ROLLOUT = {"objects": pile(16, 0.07), "pushes": [PUSH] * 4}
LONG_PREDICT = {"objects": pile(16, 0.07), "push": PUSH}
SMALL = {"objects": scene_objects(3, seed=11), "push": PUSH}


class Cutting:
    """The service process with a 2 s request deadline and its Zenoh endpoint."""

    def __init__(self, process: ServiceProcess, zenoh: str) -> None:
        self.process, self.zenoh, self.url = process, zenoh, process.url


@pytest.fixture(scope="module")
def cutting() -> Iterator[Cutting]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        port=free_port(),
        zenoh_listen=[endpoint],
        request_timeout_s=TIMEOUT_S,
        watchdog_grace_s=3.0,
    )
    process = ServiceProcess(settings).start()
    try:
        yield Cutting(process.wait(), endpoint)
    finally:
        process.stop()


def _answer(body: dict[str, Any]) -> dict[str, Any]:
    """An answer without what changes from call to call (timing, batch size)."""
    return {k: v for k, v in body.items() if k not in ("timing_ms", "batch_size")}


def _is_deadline_answer(answer: dict[str, Any]) -> None:
    error = answer["error"]
    assert (error["status"], error["code"]) == (504, "timeout"), answer
    assert f"deadline of {TIMEOUT_S:g} s" in error["message"], answer


def _metrics(client: httpx.Client, url: str) -> str:
    return client.get(f"{url}/metrics").text


def test_a_long_rollout_is_cut_at_its_deadline_and_the_service_stays_ready_and_correct(
    cutting: Cutting,
) -> None:
    url = cutting.url
    with httpx.Client(timeout=60) as client:
        status, before = post(client, f"{url}/v1/predict", SMALL)
        assert status == 200, before
        text = _metrics(client, url)
        cancelled = metric(text, "sqpd_cancelled_requests_total", 'operation="rollout"')
        computed = metric(text, "sqpd_compute_seconds_sum", 'operation="rollout"')
        slowest, probes = 0.0, 0
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            start = time.perf_counter()
            long = pool.submit(post, client, f"{url}/v1/rollout", LONG_ROLLOUT)
            while not long.done():
                for path in ("/readyz", "/livez", "/healthz"):
                    asked = time.perf_counter()
                    assert client.get(f"{url}{path}", timeout=5).status_code == 200, path
                    slowest = max(slowest, time.perf_counter() - asked)
                    probes += 1
                time.sleep(0.05)
            status, answer = long.result()
        elapsed = time.perf_counter() - start
        assert status == 504
        _is_deadline_answer(answer)
        assert TIMEOUT_S <= elapsed < TIMEOUT_S + SLACK_S
        assert probes >= 6
        assert slowest < 1.0
        # The worker stopped the rollout: the next request is answered at once, as before.
        asked = time.perf_counter()
        status, after = post(client, f"{url}/v1/predict", SMALL)
        assert status == 200, after
        assert time.perf_counter() - asked < SLACK_S
        assert _answer(after) == _answer(before)
        assert client.get(f"{url}/readyz", timeout=1).status_code == 200
        text = _metrics(client, url)
    assert metric(text, "sqpd_cancelled_requests_total", 'operation="rollout"') == cancelled + 1
    # The model call ended at the deadline, not after the pushes (the first alone takes ~5 s).
    spent = metric(text, "sqpd_compute_seconds_sum", 'operation="rollout"') - computed
    assert spent < TIMEOUT_S + SLACK_S


def test_a_long_request_over_zenoh_query_and_stream_is_cut_at_its_deadline(
    cutting: Cutting,
) -> None:
    session = zenoh_session("peer", [cutting.zenoh])
    try:
        ok, before = zenoh_call(session, "sqpd/v1/predict", SMALL, timeout=30)
        assert ok, before
        start = time.perf_counter()
        ok, cut = zenoh_call(session, "sqpd/v1/rollout", LONG_ROLLOUT, timeout=30)
        assert not ok
        _is_deadline_answer(cut)
        assert time.perf_counter() - start < TIMEOUT_S + SLACK_S
        got: queue.Queue[bytes] = queue.Queue()
        sub = session.declare_subscriber(
            "sqpd/v1/predictions/cutter", lambda s: got.put(s.payload.to_bytes())
        )
        time.sleep(0.3)  # let the subscription reach the service
        start = time.perf_counter()
        session.put("sqpd/v1/scenes/cutter", codec.encode(LONG_PREDICT, codec.MSGPACK))
        streamed = codec.decode(got.get(timeout=30))
        assert time.perf_counter() - start < TIMEOUT_S + SLACK_S
        _is_deadline_answer(streamed)
        sub.undeclare()
        start = time.perf_counter()
        ok, after = zenoh_call(session, "sqpd/v1/predict", SMALL, timeout=30)
        assert ok, after
        assert time.perf_counter() - start < SLACK_S  # the worker is free again
        assert _answer(after) == _answer(before)
    finally:
        session.close()
    with httpx.Client(timeout=10) as client:
        text = _metrics(client, cutting.url)
        assert client.get(f"{cutting.url}/readyz", timeout=1).status_code == 200
    assert metric(text, "sqpd_cancelled_requests_total", 'operation="predict"') >= 1


def test_a_cut_request_leaves_its_batch_mates_refusals_and_answers_alone() -> None:
    core = ModelCore.load(BUNDLED_WEIGHTS)
    refused = PredictRequest.model_validate(
        {"point_cloud": {"points": cluster_cloud(24)}, "push": PUSH}
    )
    late = PredictRequest.model_validate(SMALL)
    now = time.perf_counter()
    results = core.run("predict", [refused, late], Deadline.of([now + 60, now - 1.0]))
    assert isinstance(results[0], RequestError)
    assert results[0].details[0].rule == "too_many_segments"
    assert isinstance(results[1], Cancelled)
    within = RolloutRequest.model_validate({"objects": SMALL["objects"], "pushes": [PUSH] * 2})
    cut = RolloutRequest.model_validate({"objects": SMALL["objects"], "pushes": [PUSH] * 3})
    rollouts = core.run("rollout", [within, cut], Deadline.of([now + 60, now - 1.0]))
    assert isinstance(rollouts[0], RolloutResponse)
    assert len(rollouts[0].steps) == 2
    assert isinstance(rollouts[1], Cancelled)
    assert "after 0 of 3 pushes" in str(rollouts[1])
