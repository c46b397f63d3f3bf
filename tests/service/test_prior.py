"""The prior of a closed loop through the real service (bundled models, HTTP and Zenoh): a
MuJoCo scene of touching objects is predicted, re-observed by the depth camera after the push
and recognised with the prediction as prior; each answer object's identity names the prior
object it continues. Wrong priors get a 422 naming the field and the rule on both transports."""

from __future__ import annotations

from typing import Any

import httpx
import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client import SqpdClient, prior_from
from sqpd.client.schema import Pose, PredictResponse, RecognizeResponse, SceneObject
from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.client.zenoh_client import ZenohClient
from tests.service.conftest import Secured
from tests.service.helpers import scene_objects, zenoh_call
from tests.service.hostile import PUSH, TOKEN, cluster_cloud

Record = dict[str, NDArray[Any]]


@pytest.fixture(scope="module")
def pushed() -> list[Record]:
    """Two pushes on one packed scene of 3 objects (gaps 0–2 mm), real MuJoCo."""
    from sqpd.client.sim.episode import SceneConfig, simulate_scene
    from sqpd.client.sim.task import PlacementConfig

    cfg = SceneConfig(n_objects=3, size_set="fresh", pushes=2,
                      placement=PlacementConfig(contact_gap=(0.0, 0.002)))  # fmt: skip
    records = simulate_scene(cfg, 8, 2, 0)  # the pushed object moves 5.5 cm
    assert [int(r["status"]) for r in records] == [0, 0]
    return records


def _push(record: Record) -> tuple[list[float], list[float]]:
    return record["push_start"].tolist(), record["push_direction"].tolist()


def _near(objects: list[Any], prior: list[SceneObject]) -> list[int]:
    """For each answer object, the prior object whose centre is nearest (xy)."""
    centres = np.array([p.pose.position[:2] for p in prior])
    return [
        int(np.argmin(np.linalg.norm(centres - np.array(_pose(o).position[:2]), axis=1)))
        for o in objects
    ]


def _pose(obj: Any) -> Any:
    return obj.pose if hasattr(obj, "pose") else obj.pose_before


def _check_identities(
    answer: RecognizeResponse | PredictResponse, prior: list[SceneObject]
) -> None:
    identities = [-1 if o.identity is None else o.identity for o in answer.objects]
    assert sorted(identities) == list(range(len(prior))), identities  # all continued, once
    assert identities == _near(answer.objects, prior)


def test_a_prediction_as_prior_keeps_identities_over_http_and_zenoh(
    secured: Secured, pushed: list[Record]
) -> None:
    first, second = pushed
    with SqpdClient(secured.url, token=TOKEN, timeout=60) as http:
        predicted = http.predict(point_cloud=first["cloud_before"], push=_push(first),
                                 table_z=TABLE_Z, segmentation="contact")  # fmt: skip
        # Without a prior the identities are the answer's indices.
        assert [o.identity for o in predicted.objects] == [0, 1, 2]
        prior = prior_from(predicted)
        recognised = http.recognize(point_cloud=second["cloud_before"], table_z=TABLE_Z,
                                    prior=prior)  # fmt: skip
        reversed_answer = http.recognize(point_cloud=second["cloud_before"], table_z=TABLE_Z,
                                         prior=prior[::-1])  # fmt: skip
        http_predict = http.predict(point_cloud=second["cloud_before"], push=_push(second),
                                    table_z=TABLE_Z, prior=prior)  # fmt: skip
    _check_identities(recognised, prior)
    _check_identities(reversed_answer, prior[::-1])
    _check_identities(http_predict, prior)
    # The objects are recognised from the new cloud, not copied from the prior: each is where
    # the simulation left it after the first push.
    truth = second["positions_before"][:3, :2]
    for obj in recognised.objects:
        error = np.min(np.linalg.norm(truth - np.array(obj.pose.position[:2]), axis=1))
        assert error < 0.006
    with ZenohClient([secured.zenoh], token=TOKEN, timeout=60) as zenoh:
        zenoh_predict = zenoh.predict(point_cloud=second["cloud_before"], push=_push(second),
                                      table_z=TABLE_Z, prior=prior)  # fmt: skip
        zenoh_recognised = zenoh.recognize(point_cloud=second["cloud_before"], table_z=TABLE_Z,
                                           prior=prior)  # fmt: skip
    assert [o.identity for o in zenoh_predict.objects] == [o.identity for o in http_predict.objects]
    assert [o.identity for o in zenoh_recognised.objects] == [
        o.identity for o in recognised.objects
    ]


def test_a_cloud_object_no_prior_object_claims_gets_a_new_identity(secured: Secured) -> None:
    cloud = cluster_cloud(3, points=200)  # three 4 cm clusters 0.2 m apart, table at z = 0
    with SqpdClient(secured.url, token=TOKEN, timeout=60) as http:
        plain = http.recognize(point_cloud=cloud, table_z=0.0)
        prior = [SceneObject(shape=o.shape, pose=o.pose) for o in plain.objects]
        # Keep the prior of one cluster only, and add one far from every cluster.
        far_pose = Pose(position=(5.0, 5.0, 0.02), orientation=(0, 0, 0, 1))
        far = SceneObject(shape=prior[0].shape, pose=far_pose)
        answer = http.recognize(point_cloud=cloud, table_z=0.0, prior=[far, prior[1]])
    identities = sorted(o.identity or 0 for o in answer.objects)
    assert len(answer.objects) == 3
    assert identities == [1, 2, 3]  # prior[1] continued, two new ones numbered from len(prior)
    kept = next(o for o in answer.objects if o.identity == 1)
    assert np.allclose(kept.pose.position, prior[1].pose.position, atol=2e-3)


def _rules(answer: Any) -> set[tuple[str, str]]:
    return {(d["field"], d["rule"]) for d in answer["error"]["details"]}


_CUBE = scene_objects(1, seed=0, penetrating=False)[0]
_CLOUD = {"points": cluster_cloud(2)}
_BAD_PRIORS = [
    ("recognize", {"point_cloud": _CLOUD, "prior": [_CUBE] * 17},
     ("prior", "too_long")),
    ("predict", {"point_cloud": _CLOUD, "push": PUSH, "prior": [_CUBE] * 17},
     ("prior", "too_long")),
    ("recognize", {"point_cloud": _CLOUD, "prior": [
        {**_CUBE, "pose": {**_CUBE["pose"], "position": [150.0, 0.0, 0.0]}}]},
     ("prior.0.pose.position.0", "position_out_of_workspace")),
    ("recognize", {"point_cloud": _CLOUD, "prior": [
        {**_CUBE, "pose": {**_CUBE["pose"], "position": [float("nan"), 0.0, 0.0]}}]},
     ("prior.0.pose.position.0", "finite_number")),
    ("recognize", {"point_cloud": _CLOUD, "prior": [
        {**_CUBE, "shape": {**_CUBE["shape"], "size": [0.5, 0.03, 0.03]}}]},
     ("prior.0.shape.size.0", "less_than_equal")),
    ("predict", {"objects": [_CUBE], "push": PUSH, "prior": [_CUBE]},
     ("<body>", "prior_without_point_cloud")),
]  # fmt: skip


@pytest.mark.parametrize(("operation", "body", "detail"), _BAD_PRIORS)
def test_a_wrong_prior_is_a_422_naming_field_and_rule_on_http_and_zenoh(
    secured: Secured, zenoh_secured: Any, operation: str, body: Any, detail: tuple[str, str]
) -> None:
    from sqpd.client import codec

    with httpx.Client(timeout=60) as client:
        response = client.post(
            f"{secured.url}/v1/{operation}",
            content=codec.encode(body, codec.MSGPACK),
            headers={"content-type": codec.MSGPACK, "accept": codec.MSGPACK,
                     "authorization": f"Bearer {TOKEN}"},
        )  # fmt: skip
    answer = codec.decode(response.content)
    assert response.status_code == 422, answer
    assert detail in _rules(answer), answer
    ok, zanswer = zenoh_call(zenoh_secured, f"sqpd/v1/{operation}", body, timeout=60, token=TOKEN)
    assert not ok
    assert zanswer["error"]["status"] == 422
    assert detail in _rules(zanswer), zanswer
