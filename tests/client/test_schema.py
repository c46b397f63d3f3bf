"""The wire schema in-process: points as binary arrays or lists, hard caps without a context,
the push direction's normalisation."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from sqpd.client import codec
from sqpd.client.schema import (
    MAX_OBJECTS,
    MAX_POINTS,
    PointCloud,
    PredictRequest,
    Push,
    RecognizeRequest,
    RepulseRequest,
)
from tests.service.helpers import scene_objects


def test_points_travel_binary_and_as_lists_alike() -> None:
    points = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    binary = codec.decode(codec.encode({"point_cloud": {"points": points}}, codec.MSGPACK))
    nested = codec.decode(codec.encode({"point_cloud": {"points": points.tolist()}}, codec.MSGPACK))
    as_json = codec.decode(
        codec.encode({"point_cloud": {"points": points}}, codec.JSON), codec.JSON
    )
    for data in (binary, nested, as_json):
        request = RecognizeRequest.model_validate(data)
        np.testing.assert_array_equal(request.point_cloud.points, points)


def test_hard_caps_hold_without_a_context() -> None:
    objects = scene_objects(1, seed=0) * (MAX_OBJECTS + 1)
    with pytest.raises(ValidationError) as info:
        RepulseRequest.model_validate({"objects": objects})
    assert info.value.errors()[0]["loc"] == ("objects",)
    RepulseRequest.model_validate({"objects": objects[:MAX_OBJECTS]})
    points = np.zeros((MAX_POINTS + 1, 3), np.float32)
    with pytest.raises(ValidationError) as info:
        RecognizeRequest.model_validate({"point_cloud": {"points": points}})
    assert info.value.errors()[0]["type"] == "too_many_points"
    RecognizeRequest.model_validate({"point_cloud": {"points": points[:MAX_POINTS]}})
    with pytest.raises(ValidationError):  # a context cannot raise the hard cap
        RepulseRequest.model_validate({"objects": objects}, context={"max_objects": 100})


def test_push_direction_is_normalised_in_the_table_plane() -> None:
    push = Push.model_validate({"start": [0, 0, 0], "direction": [3.0, 4.0, 0.01]})
    assert push.direction == pytest.approx((0.6, 0.8, 0.0))
    request = PredictRequest.model_validate(
        {"objects": scene_objects(2, seed=1), "push": {"start": [0, 0, 0], "direction": [0, 2, 0]}}
    )
    assert request.push.direction == (0.0, 1.0, 0.0)
    assert request.repulsion is True
    assert request.table_z is None


def test_a_cloud_in_millimetres_is_refused_and_a_far_one_in_metres_is_not() -> None:
    rng = np.random.default_rng(0)
    scene = rng.uniform([0.3, -0.2, 0.243], [0.7, 0.2, 0.4], size=(500, 3)).astype(np.float32)
    far = np.array([50.0, -40.0, 0.0], dtype=np.float32)
    PointCloud(points=scene + far)  # far from the origin, still a tabletop
    with pytest.raises(ValidationError) as refused:
        PointCloud(points=scene * 1000)
    (error,) = refused.value.errors()
    assert error["type"] == "points_units"
    assert "is the cloud in metres?" in error["msg"]
    # Centimetres, centred on the origin (within the ±100 m workspace), are caught too.
    with pytest.raises(ValidationError, match="is the cloud in metres"):
        PointCloud(points=(scene - scene.mean(axis=0)) * 100)
