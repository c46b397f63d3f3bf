"""The service on the bundled models: GT-path predict and rollout with the real checkpoint.

The answer is checked against the same checkpoint run directly through ``GTPipeline``, so the
service adds transport and batching but changes nothing in the prediction.
"""

from __future__ import annotations

from pathlib import Path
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
from tests.helpers import BUNDLED_WEIGHTS
from tests.service.helpers import ServiceProcess, post, scene_objects

pytestmark = pytest.mark.skipif(
    not (BUNDLED_WEIGHTS / "dynamics.json").exists(), reason="no bundled dynamics checkpoint"
)
PUSH = {"start": [-0.2, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}


def _scene(objects: list[dict[str, Any]]) -> SceneBatch:
    return wire_scene([[SceneObject.model_validate(o) for o in objects]])


def test_models_lists_the_bundled_dynamics(service: ServiceProcess, bundled_weights: Path) -> None:
    assert BUNDLED.resolve() == bundled_weights  # what the service loads without a models_dir
    with httpx.Client(timeout=30) as client:
        models = client.get(f"{service.url}/v1/models").json()["models"]
    dynamics = next(m for m in models if m["name"] == "dynamics")
    assert dynamics["loaded"] is True
    assert dynamics["training_data_hash"]


def test_predict_matches_the_pipeline_on_the_same_checkpoint(
    service: ServiceProcess, bundled_weights: Path
) -> None:
    objects = scene_objects(3, seed=2, penetrating=False)
    body = {"objects": objects, "push": PUSH, "table_z": 0.0}
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/predict", body)
        status_m, answer_m = post(client, f"{service.url}/v1/predict", body, codec.MSGPACK)
    assert status == 200, answer
    assert status_m == 200, answer_m
    repulsion = find_models(None, Settings().repulsion).repulsion
    pipeline = GTPipeline(load_dynamics(bundled_weights / "dynamics"), repulsion)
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


def _positions(objects: list[dict[str, Any]], pose: str) -> torch.Tensor:
    return torch.tensor([o[pose]["position"] for o in objects], dtype=torch.float64)


def test_rollout_chains_predictions(service: ServiceProcess) -> None:
    """Step 2 starts from step 1's final (repulsed) poses, and the two steps are what two
    predict calls chained by hand through the same service give."""
    objects = scene_objects(2, seed=4, penetrating=False)
    x, y, _ = objects[0]["pose"]["position"]
    push = {"start": [x - 0.1, y, 0.02], "direction": [1.0, 0.0, 0.0]}  # through object 0
    body = {"objects": objects, "pushes": [push, push], "table_z": 0.0}
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{service.url}/v1/rollout", body)
        assert status == 200, answer
        first, second = answer["steps"]
        chained = []
        scene = objects
        for _ in range(2):
            request = {"objects": scene, "push": push, "table_z": 0.0}
            status, predicted = post(client, f"{service.url}/v1/predict", request)
            assert status == 200, predicted
            chained.append(predicted["objects"])
            scene = [
                {"shape": o["shape"], "pose": o["pose_repulsed"]} for o in predicted["objects"]
            ]
    assert len(answer["steps"]) == 2
    moved = (_positions(first["objects"], "pose_predicted") - _positions(objects, "pose"))[:, :2]
    assert float(moved.norm(dim=-1).max()) > 0.01, "the push moved nothing: chaining is untested"
    torch.testing.assert_close(
        _positions(first["objects"], "pose_before"), _positions(objects, "pose"),
        atol=1e-6, rtol=0.0,
    )  # fmt: skip
    torch.testing.assert_close(
        _positions(second["objects"], "pose_before"), _positions(first["objects"], "pose_repulsed"),
        atol=1e-5, rtol=0.0,
    )  # fmt: skip
    for a, b in zip(second["objects"], first["objects"], strict=True):
        q_next, q_last = a["pose_before"]["orientation"], b["pose_repulsed"]["orientation"]
        assert q_next == pytest.approx(q_last, abs=1e-5)
    for step, by_hand in zip((first, second), chained, strict=True):
        for pose in ("pose_predicted", "pose_repulsed"):
            torch.testing.assert_close(
                _positions(step["objects"], pose), _positions(by_hand, pose), atol=1e-5, rtol=0.0
            )
