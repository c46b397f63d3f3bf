"""The service on the bundled models: GT-path predict and rollout with the real checkpoint.

The answer is checked against the same checkpoint run directly through ``GTPipeline``, so the
service adds transport and batching but changes nothing in the prediction.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import torch

from sqpd.client import codec
from sqpd.client.schema import SceneObject
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.pipeline import GTPipeline
from sqpd.models.scene import SceneBatch
from sqpd.service.core import wire_scene
from sqpd.service.loading import BUNDLED, find_models
from sqpd.service.settings import Settings
from tests.service.helpers import ServiceProcess, free_port, post, scene_objects

pytestmark = pytest.mark.skipif(
    not (BUNDLED / "dynamics.json").exists(), reason="no bundled dynamics checkpoint"
)
PUSH = {"start": [-0.2, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}


@pytest.fixture(scope="module")
def service() -> Iterator[ServiceProcess]:
    process = ServiceProcess(Settings(port=free_port(), zenoh_enabled=False)).start()
    try:
        yield process.wait()
    finally:
        process.stop()


def _scene(objects: list[dict[str, Any]]) -> SceneBatch:
    return wire_scene([[SceneObject.model_validate(o) for o in objects]])


def test_models_lists_the_bundled_dynamics(service: ServiceProcess) -> None:
    with httpx.Client(timeout=30) as client:
        models = client.get(f"{service.url}/v1/models").json()["models"]
    dynamics = next(m for m in models if m["name"] == "dynamics")
    assert dynamics["loaded"] is True
    assert dynamics["training_data_hash"]


def test_predict_matches_the_pipeline_on_the_same_checkpoint(service: ServiceProcess) -> None:
    objects = scene_objects(3, seed=2, penetrating=False)
    body = {"objects": objects, "push": PUSH, "table_z": 0.0}
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/predict", body)
        status_m, answer_m = post(client, f"{service.url}/v1/predict", body, codec.MSGPACK)
    assert status == 200, answer
    assert status_m == 200, answer_m
    repulsion = find_models(None, Settings().repulsion).repulsion
    pipeline = GTPipeline(load_dynamics(BUNDLED / "dynamics"), repulsion)
    scene = _scene(objects)
    step = pipeline.predict(scene, torch.tensor([PUSH["start"]]), torch.tensor([PUSH["direction"]]),
                            0.0)  # fmt: skip
    assert step.repulsed is not None
    for k, obj in enumerate(answer["objects"]):
        predicted = torch.tensor(obj["pose_predicted"]["position"])
        assert torch.allclose(predicted, step.predicted.positions[0, k], atol=1e-5)
        repulsed = torch.tensor(obj["pose_repulsed"]["position"])
        assert torch.allclose(repulsed, step.repulsed.positions[0, k], atol=1e-5)
        assert obj["pose_predicted"] == answer_m["objects"][k]["pose_predicted"]


def test_rollout_chains_predictions(service: ServiceProcess) -> None:
    objects = scene_objects(2, seed=4, penetrating=False)
    body = {"objects": objects, "pushes": [PUSH, PUSH], "table_z": 0.0}
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/rollout", body)
    assert status == 200, answer
    assert len(answer["steps"]) == 2
