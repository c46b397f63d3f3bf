"""Wrong input that used to reach the core (and answer 500): every case is a 4xx naming the field
and the rule, over HTTP and over Zenoh, against a service process on the bundled models; a
failing request fails alone, its batch-mates answered in the same model call."""

from __future__ import annotations

import concurrent.futures
import time
from typing import Any

import httpx
import numpy as np
import pytest

from sqpd.client import codec
from sqpd.service.core import ModelCore
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.conftest import Secured
from tests.service.helpers import metric, scene_objects, zenoh_call
from tests.service.hostile import (
    HOSTILE,
    PUSH,
    TOKEN,
    cluster_cloud,
    far_object_predict,
    pile,
    wide_clusters,
)

pytestmark = [
    pytest.mark.timeout(300),
    pytest.mark.skipif(
        not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled checkpoints"
    ),
]

AUTH = {"authorization": f"Bearer {TOKEN}"}


def _post(client: httpx.Client, url: str, body: Any) -> tuple[int, Any]:
    response = client.post(
        url,
        content=codec.encode(body, codec.MSGPACK),
        headers={"content-type": codec.MSGPACK, "accept": codec.MSGPACK, **AUTH},
    )
    return response.status_code, codec.decode(response.content)


def _rules(answer: Any) -> set[tuple[str, str]]:
    return {(d["field"], d["rule"]) for d in answer["error"]["details"]}


@pytest.mark.parametrize("case", HOSTILE, ids=[c.name for c in HOSTILE])
def test_wrong_input_is_a_4xx_naming_field_and_rule_on_http_and_zenoh(
    secured: Secured, zenoh_secured: Any, case: Any
) -> None:
    process = secured.process
    with httpx.Client(timeout=60) as client:
        status, answer = _post(client, f"{process.url}/v1/{case.operation}", case.body)
        assert status == case.status, answer
        assert case.detail in _rules(answer), answer
        ok, zanswer = zenoh_call(
            zenoh_secured, f"sqpd/v1/{case.operation}", case.body, timeout=60, token=TOKEN
        )
        assert not ok
        assert zanswer["error"]["status"] == case.status
        assert case.detail in _rules(zanswer), zanswer
        assert client.get(f"{process.url}/readyz", timeout=1.0).status_code == 200


def test_a_prediction_near_the_workspace_edge_stays_a_valid_answer(
    secured: Secured,
) -> None:
    with httpx.Client(timeout=60) as client:
        status, answer = _post(client, f"{secured.url}/v1/predict", far_object_predict(99.95))
    assert status == 200, answer
    assert all(abs(o["pose_predicted"]["position"][0]) < 1e3 for o in answer["objects"])


def test_clouds_of_wide_clusters_that_recognise_within_bounds_are_answered(
    secured: Secured,
) -> None:
    # One 0.55 m cluster recognises as half-lengths below 0.3 m: a valid recognize answer (the
    # volume cap applies where voxel work follows: predict and rollout).
    with httpx.Client(timeout=60) as client:
        status, answer = _post(
            client,
            f"{secured.url}/v1/recognize",
            {"point_cloud": {"points": wide_clusters(0.55, 1)}},
        )
    assert status == 200, answer
    assert len(answer["objects"]) == 1


@pytest.mark.parametrize("path", ["/v1/repulse", "/v1/models"])
def test_a_non_ascii_bearer_token_is_401(secured: Secured, path: str) -> None:
    url = f"{secured.url}{path}"
    headers = {b"authorization": "Bearer s3crét✓".encode()}
    with httpx.Client(timeout=30) as client:
        if path == "/v1/models":
            response = client.get(url, headers=headers)
        else:
            body = {"objects": scene_objects(2, seed=1)}
            response = client.post(url, json=body, headers=headers)
        assert response.status_code == 401, response.text
        assert response.json()["error"]["code"] == "unauthorized"
        assert client.get(url if path == "/v1/models" else f"{secured.url}/v1/models",
                          headers=AUTH).status_code == 200  # fmt: skip


def test_a_failing_request_fails_alone_in_its_batch(secured: Secured) -> None:
    process = secured.process
    good = [
        {"objects": scene_objects(2, seed=40 + i, penetrating=False),
         "push": {"start": [-0.3, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}}
        for i in range(4)
    ]  # fmt: skip
    bad = {"point_cloud": {"points": cluster_cloud(24)},
           "push": {"start": [-0.3, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}}  # fmt: skip
    url = f"{process.url}/v1/predict"
    with httpx.Client(timeout=60) as client:
        before = metric(client.get(f"{process.url}/metrics").text,
                        "sqpd_isolated_batches_total", 'operation="predict"')  # fmt: skip
        with concurrent.futures.ThreadPoolExecutor(5) as pool:
            futures = [pool.submit(_post, client, url, body) for body in [bad, *good]]
            answers = [f.result() for f in futures]
        after = metric(client.get(f"{process.url}/metrics").text,
                       "sqpd_isolated_batches_total", 'operation="predict"')  # fmt: skip
    status, error = answers[0]
    assert status == 422
    assert ("point_cloud.points", "too_many_segments") in _rules(error)
    assert [s for s, _ in answers[1:]] == [200] * 4
    # Answered in one model call with the failing request, not rerun one by one.
    assert max(a["batch_size"] for _, a in answers[1:]) >= 3
    assert after == before


def test_too_many_segments_are_refused_before_recognition_runs() -> None:
    core = ModelCore.load(BUNDLED_WEIGHTS)
    assert core.r is not None
    from sqpd.client.schema import RecognizeRequest, RecognizeResponse

    calls: list[int] = []
    hook = core.r.recognition.register_forward_hook(lambda m, i, o: calls.append(len(i[0])))
    over = RecognizeRequest.model_validate({"point_cloud": {"points": cluster_cloud(24)}})
    within = RecognizeRequest.model_validate({"point_cloud": {"points": cluster_cloud(3)}})
    results = core.recognize([over, within])
    hook.remove()
    assert isinstance(results[0], Exception)
    assert isinstance(results[1], RecognizeResponse)
    assert len(results[1].objects) == 3
    assert calls == [3]  # only the three segments of the second cloud were recognised


def test_the_cluster_builders_make_what_the_cases_say() -> None:
    cloud = cluster_cloud(24)
    assert cloud.shape == (24 * 80, 3)
    centres = cloud.reshape(24, 80, 3).mean(axis=1)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.eye(24)
    assert gaps.min() > 0.1
    wide = wide_clusters(2.0, 2)
    assert np.ptp(wide[: len(wide) // 2, 0]) > 1.9


def test_a_rollout_of_32_pushes_on_16_tabletop_objects_is_within_the_budget(
    secured: Secured,
) -> None:
    objects = [
        {"shape": {"size": [0.03] * 3, "exponents": [0.2, 0.2]},
         "pose": {"position": [0.08 * (i % 4), 0.08 * (i // 4), 0.03], "orientation": [0, 0, 0, 1]}}
        for i in range(16)
    ]  # fmt: skip
    with httpx.Client(timeout=120) as client:
        status, answer = _post(client, f"{secured.url}/v1/rollout",
                               {"objects": objects, "pushes": [PUSH] * 32})  # fmt: skip
    assert status == 200, answer
    assert len(answer["steps"]) == 32


def test_probes_answer_while_the_worker_is_busy(secured: Secured) -> None:
    """16 large objects piled into each other, one push: within the budget, seconds of voxel
    work on the worker; /readyz and /livez keep answering within a second meanwhile."""
    body = {"objects": pile(16, 0.07), "pushes": [PUSH]}
    with httpx.Client(timeout=120) as client, concurrent.futures.ThreadPoolExecutor(1) as pool:
        busy = pool.submit(_post, client, f"{secured.url}/v1/rollout", body)
        slowest, probes = 0.0, 0
        while not busy.done():
            for path in ("/readyz", "/livez"):
                started = time.perf_counter()
                assert client.get(f"{secured.url}{path}", timeout=5).status_code == 200
                slowest = max(slowest, time.perf_counter() - started)
                probes += 1
            time.sleep(0.05)
        status, answer = busy.result()
    assert status == 200, answer
    assert probes >= 10  # the worker was busy long enough to be probed
    assert slowest < 1.0
