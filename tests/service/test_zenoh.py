"""The Zenoh side against service processes: peer mode on loopback (A) and client mode
through a router session (B, with a test dynamics model)."""

from __future__ import annotations

import queue
import time
from typing import Any

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sqpd.client import codec
from tests.service.conftest import Services
from tests.service.helpers import post, scene_objects, zenoh_call
from tests.service.test_http import PUSH, assert_close

pytestmark = pytest.mark.timeout(120)


def test_repulse_same_answer_on_zenoh_json_and_msgpack(services: Services, zenoh_a: Any) -> None:
    body = {"objects": scene_objects(3, seed=11)}
    ok, answer_z = zenoh_call(zenoh_a, "sqpd/v1/repulse", body)
    assert ok, answer_z
    with httpx.Client(timeout=30) as client:
        _, answer_j = post(client, f"{services.a.url}/v1/repulse", body, codec.JSON)
        _, answer_m = post(client, f"{services.a.url}/v1/repulse", body, codec.MSGPACK)
    assert_close(answer_z, answer_j)
    assert_close(answer_z, answer_m)


def test_zenoh_errors_are_error_replies_with_the_error_body(zenoh_a: Any) -> None:
    ok, answer = zenoh_call(
        zenoh_a, "sqpd/v1/predict", {"objects": scene_objects(2, 1), "push": PUSH}
    )
    assert not ok
    assert answer["error"]["status"] == 503
    assert answer["error"]["code"] == "model_not_loaded"
    assert answer["error"]["model"] == "dynamics"
    ok, answer = zenoh_call(zenoh_a, "sqpd/v1/repulse", {"objects": [], "extra": 1})
    assert not ok
    assert answer["error"]["status"] == 422
    fields = {d["field"] for d in answer["error"]["details"]}
    assert fields == {"objects", "extra"}
    # Payloads that are not msgpack: 400 decode_error naming the whole payload, never 422.
    for key, payload in (("sqpd/v1/repulse", b"\xc1\xc1"), ("sqpd/v1/recognize", b"")):
        ok, answer = zenoh_call(zenoh_a, key, payload)
        assert not ok
        assert answer["error"]["status"] == 400, (key, answer)
        assert answer["error"]["code"] == "decode_error"
        details = [(d["field"], d["rule"]) for d in answer["error"]["details"]]
        assert details == [("<body>", "malformed")], (key, details)


def test_concurrent_zenoh_queries_are_batched(services: Services, zenoh_a: Any) -> None:
    bodies = [{"objects": scene_objects(2, seed=200 + i)} for i in range(20)]
    receivers = [
        zenoh_a.get("sqpd/v1/repulse", payload=codec.encode(b, codec.MSGPACK), timeout=30)
        for b in bodies
    ]
    answers = []
    for receiver in receivers:
        replies = list(receiver)
        assert len(replies) == 1
        assert replies[0].ok is not None
        answers.append(codec.decode(replies[0].ok.payload.to_bytes()))
    assert max(a["batch_size"] for a in answers) > 1
    for body, answer in zip(bodies, answers, strict=True):
        ok, single = zenoh_call(zenoh_a, "sqpd/v1/repulse", body)
        assert ok
        assert_close(answer, single, tol=1e-6)


def test_stream_mode_publishes_error_without_dynamics(zenoh_a: Any) -> None:
    got: queue.Queue[Any] = queue.Queue()
    sub = zenoh_a.declare_subscriber(
        "sqpd/v1/predictions/robot7", lambda s: got.put(s.payload.to_bytes())
    )
    time.sleep(0.5)
    zenoh_a.put(
        "sqpd/v1/scenes/robot7",
        codec.encode({"objects": scene_objects(2, 1), "push": PUSH}, codec.MSGPACK),
    )
    answer = codec.decode(got.get(timeout=20))
    assert answer["error"]["code"] == "model_not_loaded"
    sub.undeclare()


def test_client_mode_through_router_predict_rollout_and_stream(
    services: Services, zenoh_router: Any
) -> None:
    objects = scene_objects(3, seed=21, penetrating=False)
    start = [objects[0]["pose"]["position"][0] - 0.1, objects[0]["pose"]["position"][1], 0.02]
    push = {"start": start, "direction": [2.0, 0.0, 0.0]}
    body = {"objects": objects, "push": push}
    ok, answer = zenoh_call(zenoh_router, "robots/sqpd/predict", body)
    assert ok, answer
    with httpx.Client(timeout=30) as client:
        status, answer_http = post(client, f"{services.b.url}/v1/predict", body, codec.MSGPACK)
        assert status == 200
        assert_close(answer, answer_http)
        dxs = [
            o["pose_predicted"]["position"][0] - o["pose_before"]["position"][0]
            for o in answer["objects"]
        ]
        # The test model moves one object the push distance; the direction was normalised.
        assert sorted(dxs)[-1] == pytest.approx(0.1, abs=1e-6)
        assert sorted(dxs)[:-1] == pytest.approx([0.0, 0.0], abs=1e-6)
        moved = answer["objects"][dxs.index(max(dxs))]
        assert answer["models"]["dynamics"] == "test-nearest-0"
        assert moved["pose_repulsed"] is not None
        assert answer["repulsion"] is not None
        # Without repulsion: no repulsed poses.
        status, plain = post(client, f"{services.b.url}/v1/predict", {**body, "repulsion": False})
        assert status == 200
        assert plain["repulsion"] is None
        assert plain["objects"][0]["penetration"]["repulsed"] is None
        # Rollout: each step starts where the previous ended.
        status, roll = post(
            client, f"{services.b.url}/v1/rollout", {"objects": objects, "pushes": [push, push]}
        )
        assert status == 200
        assert len(roll["steps"]) == 2
        first, second = roll["steps"]
        for a, b in zip(first["objects"], second["objects"], strict=True):
            assert_close(a["pose_repulsed"], b["pose_before"])
        # The R path still needs recognition.
        status, err = post(
            client, f"{services.b.url}/v1/predict", {"point_cloud": {"points": [[0, 0, 0]]},
                                                     "push": push},
        )  # fmt: skip
        assert status == 503
        assert err["error"]["model"] == "recognition"
    got: queue.Queue[Any] = queue.Queue()
    sub = zenoh_router.declare_subscriber(
        "robots/sqpd/predictions/arm-2", lambda s: got.put(s.payload.to_bytes())
    )
    time.sleep(0.5)
    zenoh_router.put("robots/sqpd/scenes/arm-2", codec.encode(body, codec.MSGPACK))
    streamed = codec.decode(got.get(timeout=20))
    assert_close(streamed, answer)
    sub.undeclare()


_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers(-(2**63), 2**63 - 1) | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.sampled_from(["objects", "shape", "pose", "size", "dtype", "shape",
                                       "data", "point_cloud", "points", "push", "x"]),
                      children, max_size=4),
    max_leaves=20,
)  # fmt: skip


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(payload=_values | st.binary(max_size=64))
def test_fuzzed_zenoh_payloads_get_a_4xx_error_reply(zenoh_a: Any, payload: Any) -> None:
    data = payload if isinstance(payload, bytes) else codec.encode(payload, codec.MSGPACK)
    ok, answer = zenoh_call(zenoh_a, "sqpd/v1/repulse", data, timeout=20)
    assert not ok
    # Which 4xx is decided here, independently: undecodable → 400, decodable but invalid → 422.
    try:
        codec.decode(data, codec.MSGPACK)
    except codec.CodecError:
        expected = (400, "decode_error")
    else:
        expected = (422, "validation_error")
    assert (answer["error"]["status"], answer["error"]["code"]) == expected, answer
    assert answer["error"]["details"]
