"""The HTTP side against a real uvicorn process (service A: no dynamics checkpoint)."""

from __future__ import annotations

import copy
import http.client
import json
import math
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import numpy as np
import pytest

from sqpd.client import codec
from tests.service.conftest import Services
from tests.service.helpers import metric, post, scene_objects

PUSH = {"start": [-0.2, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}


def assert_close(a: Any, b: Any, path: str = "", tol: float = 1e-9) -> None:
    """Recursive equality, floats within ``tol``; skips ``timing_ms`` and ``batch_size``."""
    if isinstance(a, dict):
        assert isinstance(b, dict), path
        keys = set(a) - {"timing_ms", "batch_size"}
        assert keys == set(b) - {"timing_ms", "batch_size"}, path
        for k in keys:
            assert_close(a[k], b[k], f"{path}.{k}", tol)
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{path}.{i}", tol)
    elif isinstance(a, float) or isinstance(b, float):
        assert math.isclose(a, b, rel_tol=0, abs_tol=tol), f"{path}: {a} != {b}"
    else:
        assert a == b, path


@pytest.fixture(scope="module")
def client() -> Any:
    with httpx.Client(timeout=30.0) as c:
        yield c


def test_repulse_json_and_msgpack_agree(services: Services, client: httpx.Client) -> None:
    body = {"objects": scene_objects(4, seed=3)}
    url = f"{services.a.url}/v1/repulse"
    status_j, answer_j = post(client, url, body, codec.JSON)
    status_m, answer_m = post(client, url, body, codec.MSGPACK)
    assert status_j == status_m == 200
    assert_close(answer_j, answer_m)
    assert len(answer_j["objects"]) == 4
    assert answer_j["models"]["repulsion"]
    before = max(o["penetration"]["before"]["max_depth"] for o in answer_j["objects"])
    after = max(o["penetration"]["repulsed"]["max_depth"] for o in answer_j["objects"])
    assert before > 0.002
    assert answer_j["repulsion"]["converged"] == (after <= 0.005 + 1e-9)
    assert answer_j["timing_ms"]["compute"] > 0
    # A JSON request answered in msgpack (Accept) is the same answer.
    status_x, answer_x = post(client, url, body, codec.JSON, accept=codec.MSGPACK)
    assert status_x == 200
    assert_close(answer_j, answer_x)


def test_msgpack_binary_arrays_in_request(services: Services, client: httpx.Client) -> None:
    objects = scene_objects(2, seed=5)
    body = copy.deepcopy({"objects": objects})
    for obj in body["objects"]:
        obj["pose"]["position"] = np.asarray(obj["pose"]["position"], dtype=np.float64)
    status, answer = post(client, f"{services.a.url}/v1/repulse", body, codec.MSGPACK)
    assert status == 200
    _, reference = post(client, f"{services.a.url}/v1/repulse", {"objects": objects})
    assert_close(answer, reference)


def test_predict_without_dynamics_is_503_naming_the_model(
    services: Services, client: httpx.Client
) -> None:
    body = {"objects": scene_objects(2, seed=1), "push": PUSH}
    for media in (codec.JSON, codec.MSGPACK):
        status, answer = post(client, f"{services.a.url}/v1/predict", body, media)
        assert status == 503
        assert answer["error"]["code"] == "model_not_loaded"
        assert answer["error"]["model"] == "dynamics"
        assert "dynamics" in answer["error"]["message"]
    status, answer = post(
        client, f"{services.a.url}/v1/rollout", {"objects": body["objects"], "pushes": [PUSH]}
    )
    assert status == 503
    assert answer["error"]["model"] == "dynamics"
    status, answer = post(
        client, f"{services.a.url}/v1/recognize", {"point_cloud": {"points": [[0, 0, 0]]}}
    )
    assert status == 503
    assert answer["error"]["model"] == "recognition"


def test_probes_models_metrics_openapi(services: Services, client: httpx.Client) -> None:
    url = services.a.url
    assert client.get(f"{url}/livez").status_code == 200
    assert client.get(f"{url}/readyz").status_code == 200
    models = client.get(f"{url}/v1/models").json()["models"]
    by_name = {m["name"]: m for m in models}
    assert by_name["repulsion"]["loaded"] is True
    assert by_name["dynamics"]["loaded"] is False
    assert by_name["dynamics"]["detail"]
    text = client.get(f"{url}/metrics").text
    assert "# TYPE sqpd_batch_size histogram" in text
    assert "sqpd_requests_total" in text
    spec = client.get(f"{url}/openapi.json").json()
    assert "quaternion" in spec["info"]["description"].lower()
    assert "metres" in spec["info"]["description"]
    for op in ("predict", "repulse", "recognize", "rollout"):
        content = spec["paths"][f"/v1/{op}"]["post"]["requestBody"]["content"]
        assert set(content) == {codec.JSON, codec.MSGPACK}
    schemas = spec["components"]["schemas"]
    assert "metres" in json.dumps(schemas["Pose"])
    assert "(x, y, z, w)" in json.dumps(schemas["Pose"])
    assert "SceneObject" in schemas
    assert "ErrorBody" in schemas


def test_unknown_route_and_method_give_error_bodies(
    services: Services, client: httpx.Client
) -> None:
    r = client.get(f"{services.a.url}/v1/nothing")
    assert r.status_code == 404
    assert r.json()["error"]["code"] == "not_found"
    r = client.get(f"{services.a.url}/v1/repulse")
    assert r.status_code == 405
    assert r.json()["error"]["code"] == "method_not_allowed"


def _set(body: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    body = copy.deepcopy(body)
    parts = path.split(".")
    node: Any = body
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node[part]
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return body


REPULSE = {"objects": scene_objects(2, seed=2)}
PREDICT = {"objects": scene_objects(2, seed=2), "push": PUSH}

# (operation, body, expected field, expected rule); sent as JSON text where NaN/inf matter.
CASES: list[tuple[str, str, Any, str, str]] = [
    ("nan", "repulse", _set(REPULSE, "objects.0.shape.size.1", math.nan),
     "objects.0.shape.size.1", "finite_number"),
    ("inf", "repulse", _set(REPULSE, "objects.1.pose.position.0", math.inf),
     "objects.1.pose.position.0", "finite_number"),
    ("size-shape", "repulse", _set(REPULSE, "objects.0.shape.size", [0.1, 0.1]),
     "objects.0.shape.size.2", "missing"),
    ("quaternion-shape", "repulse", _set(REPULSE, "objects.0.pose.orientation", [0, 0, 1]),
     "objects.0.pose.orientation.3", "missing"),
    ("quaternion-zero", "repulse", _set(REPULSE, "objects.0.pose.orientation", [0, 0, 0, 0]),
     "objects.0.pose.orientation", "quaternion_zero"),
    ("size-zero", "repulse", _set(REPULSE, "objects.0.shape.size.0", 0.0),
     "objects.0.shape.size.0", "greater_than_equal"),
    ("size-subnormal", "repulse", _set(REPULSE, "objects.0.shape.size.0", 1e-323),
     "objects.0.shape.size.0", "greater_than_equal"),
    ("size-large", "repulse", _set(REPULSE, "objects.0.shape.size.0", 1.5),
     "objects.0.shape.size.0", "less_than_equal"),
    ("volume-large", "repulse",
     _set(REPULSE, "objects.0.shape.size", [0.3, 0.3, 0.3]),
     "objects", "objects_too_large"),
    ("coordinate-huge", "repulse", _set(REPULSE, "objects.0.pose.position.0", 1e39),
     "objects.0.pose.position.0", "less_than_equal"),
    ("quaternion-huge", "repulse", _set(REPULSE, "objects.0.pose.orientation.0", 1e200),
     "objects.0.pose.orientation.0", "less_than_equal"),
    ("exponent-low", "repulse", _set(REPULSE, "objects.0.shape.exponents.0", 0.05),
     "objects.0.shape.exponents.0", "greater_than_equal"),
    ("exponent-high", "repulse", _set(REPULSE, "objects.0.shape.exponents.1", 2.5),
     "objects.0.shape.exponents.1", "less_than_equal"),
    ("too-many-objects", "repulse", {"objects": scene_objects(2, seed=2) * 9},
     "objects", "too_long"),
    ("no-objects", "repulse", {"objects": []}, "objects", "too_short"),
    ("unknown-top", "repulse", {**REPULSE, "colour": "red"}, "colour", "extra_forbidden"),
    ("unknown-nested", "repulse", _set(REPULSE, "objects.0.pose.frame", "base"),
     "objects.0.pose.frame", "extra_forbidden"),
    ("missing", "repulse", {}, "objects", "missing"),
    ("push-zero", "predict", _set(PREDICT, "push.direction", [0.0, 0.0, 0.0]),
     "push.direction", "push_direction_zero"),
    ("push-vertical", "predict", _set(PREDICT, "push.direction", [0.0, 0.0, 1.0]),
     "push.direction", "push_direction_zero"),
    ("push-tilted", "predict", _set(PREDICT, "push.direction", [1.0, 0.0, 0.5]),
     "push.direction", "push_direction_tilted"),
    ("push-nan", "predict", _set(PREDICT, "push.start.0", math.nan),
     "push.start.0", "finite_number"),
    ("table-inf", "predict", {**PREDICT, "table_z": -math.inf}, "table_z", "finite_number"),
    ("both-inputs", "predict", {**PREDICT, "point_cloud": {"points": [[0, 0, 0]]}},
     "<body>", "objects_xor_point_cloud"),
    ("neither-input", "predict", {"push": PUSH}, "<body>", "objects_xor_point_cloud"),
    ("points-shape", "recognize", {"point_cloud": {"points": [[0.0, 0.0]]}},
     "point_cloud.points", "points_shape"),
    ("points-nan", "recognize", {"point_cloud": {"points": [[0.0, math.nan, 0.0]]}},
     "point_cloud.points", "finite_number"),
    ("points-empty", "recognize", {"point_cloud": {"points": np.zeros((0, 3), np.float32)}},
     "point_cloud.points", "points_empty"),
    ("too-many-points", "recognize",
     {"point_cloud": {"points": np.zeros((1001, 3), np.float32)}},
     "point_cloud.points", "too_many_points"),
    ("rollout-no-pushes", "rollout", {"objects": REPULSE["objects"], "pushes": []},
     "pushes", "too_short"),
]  # fmt: skip


def _json_text(body: Any) -> bytes:
    """JSON with NaN/Infinity literals allowed (what a careless client might send)."""

    def default(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        raise TypeError(type(value).__name__)

    return json.dumps(body, default=default, allow_nan=True).encode()


@pytest.mark.parametrize(
    ("name", "operation", "body", "field", "rule"), CASES, ids=[c[0] for c in CASES]
)
@pytest.mark.parametrize("media", [codec.JSON, codec.MSGPACK])
def test_validation_rules_name_field_and_rule(
    services: Services,
    client: httpx.Client,
    name: str,
    operation: str,
    body: Any,
    field: str,
    rule: str,
    media: str,
) -> None:
    data = _json_text(body) if media == codec.JSON else codec.encode(body, media)
    status, answer = post(client, f"{services.a.url}/v1/{operation}", data, media)
    assert status == 422, answer
    details = answer["error"]["details"]
    assert {"field": field, "rule": rule} in [
        {"field": d["field"], "rule": d["rule"]} for d in details
    ], details
    assert answer["error"]["code"] == "validation_error"


@pytest.mark.parametrize(
    ("array", "rule", "message"),
    [
        ({"dtype": "float32", "shape": [2, 3], "data": b"\0" * 20}, "array_byte_count",
         "binary array data has 20 bytes, but shape [2, 3] of float32 needs 24"),
        ({"dtype": "complex64", "shape": [1, 3], "data": b"\0" * 24}, "array_dtype",
         "binary array dtype must be one of ['bool', 'float16', 'float32', 'float64', 'int16', "
         "'int32', 'int64', 'int8', 'uint16', 'uint32', 'uint8'] (little-endian), "
         "got 'complex64'"),
        ({"dtype": "float32", "shape": [-1, 3], "data": b"\0" * 12}, "array_shape",
         "binary array shape must be a list of at most 8 integers, each in [0, 1000000]"),
        ({"dtype": "float32", "shape": "1,3", "data": b"\0" * 12}, "array_shape",
         "binary array shape must be a list of at most 8 integers, each in [0, 1000000]"),
    ],
    ids=["byte-count", "dtype", "negative-shape", "string-shape"],
)  # fmt: skip
def test_bad_binary_arrays_are_400_naming_the_field(
    services: Services, client: httpx.Client, array: dict[str, Any], rule: str, message: str
) -> None:
    data = codec.encode({"point_cloud": {"points": array}}, codec.MSGPACK)
    status, answer = post(client, f"{services.a.url}/v1/recognize", data, codec.MSGPACK)
    assert status == 400, answer
    assert answer["error"]["code"] == "decode_error"
    assert answer["error"]["details"] == [
        {"field": "point_cloud.points", "rule": rule, "message": message}
    ]
    assert answer["error"]["message"] == (
        f"cannot decode the {codec.MSGPACK} body: point_cloud.points: {message}"
    )


# Bodies that are not JSON / msgpack at all: refused by the decoder (400 decode_error, naming
# the whole body), before validation (422) could look at them. (body, media) → (field, rule).
_DEPTH = ".".join(["0"] * 32)  # JSON nested 100 deep: refused at the 33rd level (max_depth 32)
UNDECODABLE: list[tuple[bytes, str, str, str]] = [
    (b"{not json", codec.JSON, "<body>", "malformed"),
    (b"{not json", codec.MSGPACK, "<body>", "malformed"),  # one int, then extra bytes
    (b"\xc1", codec.JSON, "<body>", "malformed"),  # not UTF-8
    (b"\xc1", codec.MSGPACK, "<body>", "malformed"),  # 0xc1: never used in msgpack
    (b"[" * 100 + b"]" * 100, codec.JSON, _DEPTH, "max_depth"),
    (b"[" * 100 + b"]" * 100, codec.MSGPACK, "<body>", "malformed"),
    (b'{"objects": [1, 2', codec.JSON, "<body>", "malformed"),  # cut short
    (b'{"objects": [1, 2', codec.MSGPACK, "<body>", "malformed"),
]


@pytest.mark.parametrize(
    ("body", "media", "field", "rule"),
    UNDECODABLE,
    ids=[f"{b[:10]!r}-{m.split('/')[1]}" for b, m, _, _ in UNDECODABLE],
)
def test_undecodable_bodies_are_400(
    services: Services, client: httpx.Client, body: bytes, media: str, field: str, rule: str
) -> None:
    status, answer = post(client, f"{services.a.url}/v1/repulse", body, media)
    assert status == 400, answer
    assert answer["error"]["code"] == "decode_error"
    assert [(d["field"], d["rule"]) for d in answer["error"]["details"]] == [(field, rule)]


def test_media_types(services: Services, client: httpx.Client) -> None:
    url = f"{services.a.url}/v1/repulse"
    data = json.dumps(REPULSE).encode()
    r = client.post(url, content=data, headers={"content-type": "text/plain"})
    assert r.status_code == 415
    assert r.json()["error"]["code"] == "unsupported_media_type"
    r = client.post(url, content=data)
    assert r.status_code == 415
    r = client.post(
        url, content=data, headers={"content-type": "application/json", "accept": "text/html"}
    )
    assert r.status_code == 406
    assert r.json()["error"]["code"] == "not_acceptable"
    r = client.post(
        url,
        content=data,
        headers={"content-type": "application/json; charset=utf-8", "accept": "*/*"},
    )
    assert r.status_code == 200
    assert r.headers["content-type"].startswith(codec.JSON)


def test_oversize_bodies_are_413(services: Services, client: httpx.Client) -> None:
    url = f"{services.a.url}/v1/recognize"
    big = b" " * (1024 * 1024 + 10)
    r = client.post(url, content=big, headers={"content-type": codec.JSON})
    assert r.status_code == 413
    assert r.json()["error"]["code"] == "payload_too_large"

    def chunks() -> Any:
        for _ in range(20):
            yield b" " * 65536

    r = client.post(url, content=chunks(), headers={"content-type": codec.JSON})
    assert "content-length" not in r.request.headers
    assert r.status_code == 413
    assert "streamed" in r.json()["error"]["message"]


def _post_announcing(port: int, announced: int, body: bytes) -> tuple[int, Any]:
    """POST ``body`` to ``/v1/recognize`` with a ``Content-Length: announced`` header that need
    not be ``len(body)``; (status, decoded JSON answer)."""
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        connection.putrequest("POST", "/v1/recognize")
        connection.putheader("Content-Type", codec.JSON)
        connection.putheader("Content-Length", str(announced))
        connection.endheaders()
        connection.send(body)
        response = connection.getresponse()
        return response.status, json.loads(response.read())
    finally:
        connection.close()


def test_a_lying_content_length_is_refused_and_the_service_stays_up(
    services: Services, client: httpx.Client
) -> None:
    port, cap = services.a.settings.port, services.a.settings.max_body_bytes
    # More announced than the cap, a few bytes sent: 413 from the header, without waiting for
    # the rest of the body.
    status, answer = _post_announcing(port, 2 * cap, b'{"point_cloud": {}}')
    assert status == 413, answer
    assert answer["error"]["code"] == "payload_too_large"
    assert answer["error"]["message"] == f"body of {2 * cap} bytes exceeds the cap of {cap} bytes"
    # Less announced than sent: only the announced 16 bytes are read as the body, which is
    # then malformed JSON (the parser stops at char 16); the rest is not taken as body.
    body = json.dumps({"point_cloud": {"points": [[0.0, 0.0, 0.0]]}}).encode()
    status, answer = _post_announcing(port, 16, body)
    assert status == 400, answer
    assert answer["error"]["code"] == "decode_error"
    detail = answer["error"]["details"][0]
    assert (detail["field"], detail["rule"]) == ("<body>", "malformed")
    assert detail["message"].endswith("(char 16)")
    assert client.get(f"{services.a.url}/readyz").status_code == 200
    status, answer = post(client, f"{services.a.url}/v1/repulse", REPULSE)
    assert status == 200, answer


def test_twenty_concurrent_clients_are_batched(services: Services, client: httpx.Client) -> None:
    url = f"{services.a.url}/v1/repulse"
    bodies = [{"objects": scene_objects(2 + i % 3, seed=100 + i)} for i in range(20)]
    expected = [post(client, url, b)[1] for b in bodies]
    before = client.get(f"{services.a.url}/metrics").text
    label = 'operation="repulse"'

    def one(i: int) -> tuple[int, Any]:
        with httpx.Client(timeout=30.0) as c:
            return post(c, url, bodies[i], codec.MSGPACK if i % 2 else codec.JSON)

    with ThreadPoolExecutor(20) as pool:
        answers = list(pool.map(one, range(20)))
    after = client.get(f"{services.a.url}/metrics").text
    for (status, answer), reference in zip(answers, expected, strict=True):
        assert status == 200
        assert_close(answer, reference, tol=1e-6)
    calls = metric(after, "sqpd_batch_size_count", label) - metric(
        before, "sqpd_batch_size_count", label
    )
    requests = metric(after, "sqpd_batch_size_sum", label) - metric(
        before, "sqpd_batch_size_sum", label
    )
    assert requests == 20
    assert requests / calls > 1, f"{calls} model calls for 20 requests"
    assert max(a[1]["batch_size"] for a in answers) > 1


def test_killed_client_leaves_service_healthy(services: Services, client: httpx.Client) -> None:
    port = services.a.settings.port
    script = f"""
import socket, time
s = socket.create_connection(("127.0.0.1", {port}))
s.sendall(b"POST /v1/repulse HTTP/1.1\\r\\nHost: x\\r\\nContent-Type: application/json\\r\\n"
          b"Content-Length: 100000\\r\\n\\r\\n" + b"{{" + b" " * 1000)
print("sent", flush=True)
time.sleep(60)
"""
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None
    assert process.stdout.readline().strip() == "sent"
    process.kill()
    process.wait(10)
    # A client that sends a full request and dies before the answer.
    body = json.dumps(REPULSE).encode()
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(
        b"POST /v1/repulse HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )
    s.close()
    time.sleep(0.3)
    assert client.get(f"{services.a.url}/readyz").status_code == 200
    status, answer = post(client, f"{services.a.url}/v1/repulse", REPULSE)
    assert status == 200
    assert len(answer["objects"]) == 2
