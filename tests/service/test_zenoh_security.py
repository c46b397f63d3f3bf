"""Zenoh against a service process with a bearer token: the token guards queries and stream
mode, answers are signed, oversize payloads and floods are refused with bounded memory, and a
client's stream survives spoofed and malformed samples."""

from __future__ import annotations

import concurrent.futures
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from sqpd.client import SqpdError, codec
from sqpd.client.schema import PredictResponse
from sqpd.client.zenoh_auth import verify
from sqpd.client.zenoh_client import ZenohClient
from tests.service.conftest import Secured
from tests.service.helpers import scene_objects, zenoh_call
from tests.service.hostile import PUSH

pytestmark = pytest.mark.timeout(300)

REPULSE = {"objects": scene_objects(2, seed=3)}
PREDICT = {"objects": scene_objects(2, seed=4, penetrating=False), "push": PUSH}


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.parametrize("token", [None, "wrong", "s3crét✓"], ids=["none", "wrong", "non-ascii"])
def test_a_query_without_the_token_gets_unauthorized(zenoh_secured: Any, token: str | None) -> None:
    ok, answer = zenoh_call(zenoh_secured, "sqpd/v1/repulse", REPULSE, token=token)
    assert not ok
    assert (answer["error"]["status"], answer["error"]["code"]) == (401, "unauthorized")


def test_answers_to_the_token_are_signed(secured: Secured, zenoh_secured: Any) -> None:
    data = codec.encode(REPULSE, codec.MSGPACK)
    replies = list(zenoh_secured.get("sqpd/v1/repulse", payload=data, timeout=30,
                                     attachment=secured.token))  # fmt: skip
    assert len(replies) == 1
    ok = replies[0].ok
    assert ok is not None
    payload, signature = bytes(ok.payload.to_bytes()), bytes(ok.attachment.to_bytes())
    assert verify(secured.token, str(ok.key_expr), payload, signature)
    assert not verify("another", str(ok.key_expr), payload, signature)


def test_the_client_sends_the_token_and_refuses_without_it(secured: Secured) -> None:
    with ZenohClient([secured.zenoh], token=secured.token, timeout=30) as client:
        assert isinstance(client.predict(PREDICT), PredictResponse)
    with ZenohClient([secured.zenoh], timeout=30) as anonymous, pytest.raises(SqpdError) as refused:
        anonymous.repulse(REPULSE)
    assert (refused.value.status, refused.value.code) == (401, "unauthorized")


def test_the_models_queryable_wants_the_token_and_signs_its_answer(secured: Secured) -> None:
    with ZenohClient([secured.zenoh], token=secured.token, timeout=30) as client:
        assert "dynamics" in {m.name for m in client.models().models}  # a signed answer
    with ZenohClient([secured.zenoh], timeout=30) as anonymous, pytest.raises(SqpdError) as refused:
        anonymous.models()
    assert (refused.value.status, refused.value.code) == (401, "unauthorized")


def test_stream_mode_ignores_scenes_without_the_token_and_survives_spoofed_samples(
    secured: Secured, zenoh_secured: Any
) -> None:
    answers: list[Any] = []
    malformed: list[SqpdError] = []
    arrived = threading.Event()

    def on_answer(robot: str, answer: Any) -> None:
        answers.append(answer)
        arrived.set()
        if len(answers) == 1:
            raise RuntimeError("a callback that fails once")

    with ZenohClient([secured.zenoh], token=secured.token, timeout=30) as client:
        sub = client.subscribe_predictions(
            "arm9", on_answer, on_malformed=lambda robot, error: malformed.append(error)
        )
        time.sleep(0.5)
        # An anonymous peer drives stream mode: nothing is computed, nothing published.
        zenoh_secured.put("sqpd/v1/scenes/arm9", codec.encode(PREDICT, codec.MSGPACK))
        # Spoofed answers reach the subscriber: garbage, a plausible answer nobody signed, and a
        # true answer replayed without its signature. (Peers do not route for each other, so
        # they are put on the client's own session: delivered to its subscriber like a
        # neighbour's samples.)
        spoof = client.session
        spoof.put("sqpd/v1/predictions/arm9", b"\xc1 not msgpack")
        spoof.put("sqpd/v1/predictions/arm9", codec.encode({"objects": []}, codec.MSGPACK))
        spoof.put("sqpd/v1/predictions/arm9", codec.encode(client.predict(PREDICT), codec.MSGPACK))
        time.sleep(1.5)
        assert answers == []  # neither the anonymous scene nor a spoofed sample got through
        for count in (1, 2):  # the second arrives although the callback raised on the first
            arrived.clear()
            client.publish_scene("arm9", PREDICT)
            assert arrived.wait(30)
            assert len(answers) == count
        sub.close()
    assert all(isinstance(a, PredictResponse) for a in answers)
    assert sub.callback_errors == 1
    assert sub.malformed == 3
    assert len(malformed) == 3
    assert all(e.code == "bad_response" for e in malformed)


def test_a_flood_beyond_the_intake_gets_overloaded_and_the_rest_is_answered(
    secured: Secured, zenoh_secured: Any
) -> None:
    data = codec.encode(REPULSE, codec.MSGPACK)
    receivers = [
        zenoh_secured.get("sqpd/v1/repulse", payload=data, timeout=60, attachment=secured.token)
        for _ in range(40)
    ]
    with httpx.Client(timeout=5) as probe:
        started = time.perf_counter()
        assert probe.get(f"{secured.url}/readyz").status_code == 200
        assert time.perf_counter() - started < 1.0
    outcomes = []
    for receiver in receivers:
        replies = list(receiver)
        assert len(replies) == 1
        if replies[0].ok is not None:
            outcomes.append(200)
        else:
            error = codec.decode(replies[0].err.payload.to_bytes())["error"]
            outcomes.append(error["status"])
            assert error["code"] == "overloaded"
    assert 503 in outcomes
    assert outcomes.count(200) >= 8  # the room the intake has was served
    ok, _ = zenoh_call(zenoh_secured, "sqpd/v1/repulse", REPULSE, token=secured.token)
    assert ok


def test_oversize_payloads_are_refused_and_memory_stays_bounded(
    secured: Secured, zenoh_secured: Any
) -> None:
    pid = secured.process.process.pid
    assert pid is not None
    before = _rss_mib(pid)
    big = b"\x00" * (40 * 1024 * 1024)
    outcomes: list[int | None] = []

    def one(_: int) -> int | None:
        replies = list(zenoh_secured.get("sqpd/v1/recognize", payload=big, timeout=3,
                                         attachment=secured.token))  # fmt: skip
        if not replies or replies[0].err is None:
            return None
        try:
            status: int = codec.decode(replies[0].err.payload.to_bytes())["error"]["status"]
        except codec.CodecError:  # Zenoh's own timeout: dropped unanswered (see the intake)
            return None
        return status

    peak = before
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        futures = [pool.submit(one, i) for i in range(40)]
        while not all(f.done() for f in futures):
            peak = max(peak, _rss_mib(pid))
            time.sleep(0.05)
        outcomes = [f.result() for f in futures]
    # Refused by the service (413), or dropped by its session (max_message_size; eclipse-zenoh
    # 1.10.2 drops all of these 40 MB messages, though not every oversize one): never served.
    assert set(outcomes) <= {413, None}, outcomes
    # 40 payloads of 40 MB (1.6 GB) were sent; the service held a few at a time at most.
    assert peak - before < 600, (before, peak)
    ok, _ = zenoh_call(zenoh_secured, "sqpd/v1/repulse", REPULSE, token=secured.token)
    assert ok


def test_the_callback_refuses_what_the_session_let_through() -> None:
    # eclipse-zenoh 1.10.2 lets some messages over max_message_size through: the callback's
    # own size check answers them 413 before any work, and a token check 401.
    from pydantic import SecretStr

    from sqpd.service.engine import Engine
    from sqpd.service.settings import Settings
    from sqpd.service.zenoh_server import ZenohServer

    settings = Settings(max_body_bytes=1000, auth_token=SecretStr("t0ken"), zenoh_enabled=False)
    server = ZenohServer(Engine(settings), settings)
    refused = server._refusal(1001, None)
    assert refused is not None
    assert (refused.status, refused.code) == (413, "payload_too_large")
    refused = server._refusal(1000, None)
    assert refused is not None
    assert (refused.status, refused.code) == (401, "unauthorized")
