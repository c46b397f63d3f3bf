"""Request deadlines with real parts: the batcher drops a request whose deadline has passed, the
engine fails a future at its deadline even while the core is stuck, and HTTP and Zenoh (query
and stream) answer the same 504 ``timeout`` error body."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest
from prometheus_client import generate_latest

from sqpd.client import codec
from sqpd.client.schema import RepulseResponse
from sqpd.models.deadline import Deadline
from sqpd.service.batcher import DeadlineExceeded, MicroBatcher
from sqpd.service.core import ModelCore
from sqpd.service.engine import Engine, error_body
from sqpd.service.settings import Settings
from tests.service.helpers import (
    ThreadServer,
    free_port,
    metric,
    post,
    scene_objects,
    zenoh_call,
    zenoh_session,
)
from tests.service.test_http import PUSH

pytestmark = pytest.mark.timeout(60)

SLACK_S = 0.5  # the CI machine is loaded: never assert timings tighter than this


class Recorder:
    """A :class:`~sqpd.service.batcher.BatchObserver` keeping what it is told."""

    def __init__(self) -> None:
        self.batches: list[tuple[str, int]] = []
        self.dropped: list[tuple[str, float]] = []
        self.isolations: list[tuple[str, int]] = []

    def batch(self, operation: str, size: int, compute_s: float) -> None:
        self.batches.append((operation, size))

    def queued(self, operation: str, queue_s: float) -> None:
        pass

    def expired(self, operation: str, queue_s: float) -> None:
        self.dropped.append((operation, queue_s))

    def depth(self, depth: int) -> None:
        pass

    def isolated(self, operation: str, size: int) -> None:
        self.isolations.append((operation, size))


class SlowCore(ModelCore):
    """A real core (repulsion only) whose model calls record their requests, then wait for
    ``gate``: the first call holds the batcher's worker until the test opens it."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.working = threading.Event()
        self.seen: list[Any] = []

    def run(
        self, operation: str, requests: Sequence[Any], deadline: Deadline | None = None
    ) -> Sequence[Any]:
        self.seen.extend(requests)
        self.working.set()
        self.gate.wait(30)
        return super().run(operation, requests, deadline)


def _slow(holder: list[SlowCore]) -> Any:
    def factory(settings: Settings) -> ModelCore:
        core = SlowCore()
        holder.append(core)
        return core

    return factory


def _repulse_body(seed: int) -> dict[str, Any]:
    return {"objects": scene_objects(2, seed=seed)}


def test_batcher_drops_a_job_whose_deadline_passed_while_the_batch_before_ran() -> None:
    seen: list[Any] = []
    entered = threading.Event()
    gate = threading.Event()

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        seen.extend(payloads)
        entered.set()
        gate.wait(5)
        return list(payloads)

    observer = Recorder()
    batcher = MicroBatcher(handler, max_batch_size=4, observer=observer)
    batcher.start()
    try:
        first = batcher.submit("a", "first")
        assert entered.wait(5)  # the worker is in the handler with the first batch
        late = batcher.submit("a", "late", deadline=time.perf_counter() + 0.05)
        kept = batcher.submit("a", "kept", deadline=time.perf_counter() + 30)
        time.sleep(0.15)
        gate.set()
        assert first.result(5).value == "first"
        assert kept.result(5).value == "kept"
        with pytest.raises(TimeoutError, match=r"waited \d+\.\d{3} s") as info:
            late.result(5)
        assert isinstance(info.value, DeadlineExceeded)
        assert info.value.waited_s >= 0.05
    finally:
        gate.set()
        batcher.stop()
    assert seen == ["first", "kept"]  # the handler never saw the expired payload
    assert [op for op, _ in observer.dropped] == ["a"]
    assert observer.dropped[0][1] >= 0.05
    assert observer.batches == [("a", 1), ("a", 1)]  # batch sizes count only what ran


def test_engine_fails_futures_at_the_deadline_and_never_runs_the_expired_request() -> None:
    holder: list[SlowCore] = []
    engine = Engine(Settings(request_timeout_s=0.2, zenoh_enabled=False), _slow(holder))
    engine.start()
    try:
        assert engine.wait_ready(30)
        core = holder[0]
        stuck_request, late_request, fresh_request = (
            engine.validate("repulse", _repulse_body(seed)) for seed in (1, 2, 3)
        )
        start = time.perf_counter()
        stuck = engine.submit("repulse", stuck_request)
        assert core.working.wait(5)  # the core holds the stuck request
        late = engine.submit("repulse", late_request)
        # Answered at the deadline although its model call is still running, and the one
        # queued behind it too.
        with pytest.raises(TimeoutError, match=r"deadline of 0\.2 s"):
            stuck.result(5)
        with pytest.raises(TimeoutError, match=r"deadline of 0\.2 s") as info:
            late.result(5)
        elapsed = time.perf_counter() - start
        assert 0.2 <= elapsed < 0.2 + SLACK_S
        status, body = error_body(info.value)
        assert (status, body.error.code, body.error.status) == (504, "timeout", 504)
        assert "0.2 s" in body.error.message
        core.gate.set()
        fresh = engine.submit("repulse", fresh_request, timeout_s=30).result(30)
        assert isinstance(fresh, RepulseResponse)  # queued after the late one: it has gone
        assert fresh.batch_size == 1
    finally:
        for slow in holder:
            slow.gate.set()
        engine.stop()
    assert core.seen == [stuck_request, fresh_request]
    text = generate_latest(engine.metrics.registry).decode()
    assert metric(text, "sqpd_expired_requests_total", 'operation="repulse"') == 1


def test_zenoh_query_stream_and_http_past_the_deadline_get_the_504_timeout_body() -> None:
    holder: list[SlowCore] = []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(
        port=free_port(),
        request_timeout_s=0.3,
        zenoh_listen=[endpoint],
        zenoh_multicast_scouting=False,
        zenoh_workers=2,
    )
    with ThreadServer(settings, _slow(holder)) as server:
        assert server.app.state.engine.wait_ready(30)
        core = holder[0]
        session = zenoh_session("peer", [endpoint])
        try:
            start = time.perf_counter()
            ok, stuck = zenoh_call(session, "sqpd/v1/repulse", _repulse_body(1), timeout=10)
            assert time.perf_counter() - start < 0.3 + SLACK_S
            assert core.working.is_set()  # it reached the core, which never answered
            ok_late, late = zenoh_call(session, "sqpd/v1/repulse", _repulse_body(2), timeout=10)
            got: queue.Queue[bytes] = queue.Queue()
            sub = session.declare_subscriber(
                "sqpd/v1/predictions/robot1", lambda s: got.put(s.payload.to_bytes())
            )
            time.sleep(0.3)  # let the subscription reach the service
            scene = {"objects": scene_objects(2, seed=3), "push": PUSH}
            session.put("sqpd/v1/scenes/robot1", codec.encode(scene, codec.MSGPACK))
            streamed = codec.decode(got.get(timeout=10))
            sub.undeclare()
        finally:
            session.close()
        with httpx.Client(timeout=10) as client:
            status, http = post(client, f"{server.url}/v1/repulse", _repulse_body(4))
        core.gate.set()
    assert not ok
    assert not ok_late
    assert status == 504
    for answer in (stuck, late, streamed, http):
        assert answer["error"]["status"] == 504
        assert answer["error"]["code"] == "timeout"
        assert answer["error"]["message"].startswith("no answer within the request deadline")
        assert "0.3 s" in answer["error"]["message"]
    assert len(core.seen) == 1  # only the first request ever reached the model


def test_the_handler_gets_the_deadlines_and_a_failing_group_reruns_only_the_unexpired() -> None:
    calls: list[tuple[list[Any], list[Any]]] = []

    def handler(operation: str, payloads: Sequence[Any], deadlines: Sequence[Any]) -> list[Any]:
        calls.append((list(payloads), list(deadlines)))
        if len(payloads) > 1:
            time.sleep(1.2)  # the first request's deadline passes meanwhile
            raise RuntimeError("the whole group failed")
        return list(payloads)

    batcher = MicroBatcher(handler, max_batch_size=4, max_delay_s=0.05)
    batcher.start()
    try:
        now = time.perf_counter()
        short = batcher.submit("a", "short", deadline=now + 1.0)
        long = batcher.submit("a", "long", deadline=now + 30)
        assert long.result(5).value == "long"
        with pytest.raises(DeadlineExceeded):
            short.result(5)
    finally:
        batcher.stop()
    assert calls == [(["short", "long"], [now + 1.0, now + 30]), (["long"], [now + 30])]


def test_readyz_turns_503_while_the_worker_is_stuck_past_its_deadline_and_livez_stays_200() -> None:
    holder: list[SlowCore] = []
    settings = Settings(
        port=free_port(), request_timeout_s=0.3, watchdog_grace_s=0.2, zenoh_enabled=False
    )
    with ThreadServer(settings, _slow(holder)) as server:
        assert server.app.state.engine.wait_ready(30)
        core = holder[0]
        url = server.url
        with httpx.Client(timeout=10) as client, ThreadPoolExecutor(1) as pool:
            assert client.get(f"{url}/readyz").status_code == 200
            start = time.perf_counter()
            stuck = pool.submit(post, client, f"{url}/v1/repulse", _repulse_body(1))
            assert core.working.wait(5)  # the core holds the worker and ignores the deadline
            answers: list[tuple[float, int, Any]] = []
            while time.perf_counter() - start < 5:
                asked = time.perf_counter()
                response = client.get(f"{url}/readyz", timeout=1.0)
                answers.append((asked - start, response.status_code, response.json()))
                if response.status_code == 503:
                    break
                time.sleep(0.02)
            for path in ("/livez", "/healthz"):
                asked = time.perf_counter()
                assert client.get(f"{url}{path}", timeout=1.0).status_code == 200
                assert time.perf_counter() - asked < 1.0
            assert stuck.result(5)[0] == 504  # answered at its deadline while stuck
            core.gate.set()
            while time.perf_counter() - start < 10:
                if client.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                    break
                time.sleep(0.02)
            ready = client.get(f"{url}/readyz", timeout=1.0).status_code
            status, fresh = post(client, f"{url}/v1/repulse", _repulse_body(2))
    at, code, body = answers[-1]
    assert code == 503
    assert at >= 0.3 + 0.2  # not before the deadline and the grace have passed
    assert all(c == 200 for _, c, _ in answers[:-1])
    assert body["error"]["code"] == "not_ready"
    assert "stuck" in body["error"]["message"]
    assert "past its deadline" in body["error"]["message"]
    assert ready == 200
    assert status == 200
    assert len(fresh["objects"]) == 2
