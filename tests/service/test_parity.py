"""The service answers what ``sqpd eval``'s pipeline computes, on penetrating scenes.

A real uvicorn server on the bundled checkpoints; the reference is :class:`GTPipeline` built the
way ``sqpd eval`` builds it (``load_dynamics`` + ``load_repulsion_config``) on the same float32
scenes. Positions, orientations, penetration figures, repulsion iterations and rollouts must
agree; the scenes are chosen so that repulsion has work to do.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import httpx
import pytest
import torch
from torch import Tensor

from sqpd.models.checkpoints import load_dynamics, load_repulsion_config
from sqpd.models.pipeline import GTPipeline, GTPrediction
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.service.loading import BUNDLED
from sqpd.service.settings import Settings
from tests.service.helpers import ThreadServer, free_port, post, scene_objects, wait_ready

F32 = torch.float32
POSITION_TOL = 1e-5  # metres; float32 rounding of ~1 m coordinates through the network
RATIO_TOL = 1e-4  # percent


def _scene(objects: list[dict[str, Any]]) -> SceneBatch:
    def column(key: str, field: str) -> Tensor:
        return torch.tensor([o[key][field] for o in objects], dtype=F32)

    one = SceneObjects(
        column("shape", "size"), column("shape", "exponents"),
        column("pose", "position"), column("pose", "orientation"),
    )  # fmt: skip
    return SceneBatch.from_list([one])


def _push(objects: list[dict[str, Any]], angle: float) -> dict[str, list[float]]:
    """A push aimed at the first object from 8 cm away, along ``angle``."""
    direction = [float(torch.cos(torch.tensor(angle))), float(torch.sin(torch.tensor(angle))), 0.0]
    x, y, z = objects[0]["pose"]["position"]
    return {"start": [x - 0.08 * direction[0], y - 0.08 * direction[1], z], "direction": direction}


def _same_rotation(wire: list[float], reference: Tensor) -> bool:
    q = torch.nn.functional.normalize(reference.double(), dim=-1)
    return abs(abs(float(torch.tensor(wire, dtype=torch.float64) @ q)) - 1.0) < 1e-6


def _check_objects(answer: list[dict[str, Any]], step: GTPrediction, row: int) -> None:
    """Every object of one answered scene against row ``row`` of a pipeline step."""
    assert step.repulsed is not None
    assert step.penetration_repulsed is not None
    for k, obj in enumerate(answer):
        for pose, scene in (("pose_predicted", step.predicted), ("pose_repulsed", step.repulsed)):
            position = torch.tensor(obj[pose]["position"])
            assert torch.allclose(position, scene.positions[row, k], atol=POSITION_TOL), pose
            assert _same_rotation(obj[pose]["orientation"], scene.quaternions[row, k]), pose
        for name, report in (
            ("predicted", step.penetration_predicted),
            ("repulsed", step.penetration_repulsed),
        ):
            stats = obj["penetration"][name]
            assert stats["ratio"] == pytest.approx(100 * float(report.ratio[row, k]), abs=RATIO_TOL)
            assert stats["max_depth"] == pytest.approx(float(report.max_depth[row, k]), abs=1e-6)


@pytest.fixture(scope="module", params=["normalized", "radial"])
def served(request: pytest.FixtureRequest) -> Iterator[tuple[str, GTPipeline]]:
    """The bundled service with the repulsion's depth measure set, and eval's pipeline."""
    repulsion = replace(load_repulsion_config(BUNDLED / "repulsion"), distance=request.param)
    settings = Settings(
        port=free_port(), zenoh_enabled=False,
        repulsion=replace(RepulsionConfig(), distance=request.param),
    )  # fmt: skip
    pipeline = GTPipeline(load_dynamics(BUNDLED / "dynamics"), repulsion)
    with ThreadServer(settings) as server:
        wait_ready(server.url)
        yield server.url, pipeline


SCENES = [(2, 3, 0.0), (3, 11, 1.2), (4, 13, -2.0)]  # seeds where repulsion runs (bundled network)


@pytest.mark.parametrize(("count", "seed", "angle"), SCENES)
def test_predict_matches_the_pipeline_on_penetrating_scenes(
    served: tuple[str, GTPipeline], count: int, seed: int, angle: float
) -> None:
    url, pipeline = served
    objects = scene_objects(count, seed=seed)
    push = _push(objects, angle)
    with httpx.Client(timeout=60) as client:
        status, answer = post(client, f"{url}/v1/predict",
                              {"objects": objects, "push": push, "table_z": 0.0})  # fmt: skip
    assert status == 200, answer
    step = pipeline.predict(
        _scene(objects), torch.tensor([push["start"]]), torch.tensor([push["direction"]]), 0.0,
        check_overlap=True,
    )  # fmt: skip
    assert step.repulsion is not None
    assert step.overlapping_before is not None
    assert int(step.repulsion.iterations[0]) > 0, "the scene must give repulsion work"
    assert answer["repulsion"]["iterations"] == int(step.repulsion.iterations[0])
    assert answer["repulsion"]["converged"] == bool(step.repulsion.converged[0])
    assert answer["overlapping_before"] == bool(step.overlapping_before[0])
    _check_objects(answer["objects"], step, 0)


def test_ragged_rollouts_match_the_pipeline(served: tuple[str, GTPipeline]) -> None:
    url, pipeline = served
    requests: list[dict[str, Any]] = []
    for count, seed, angle in SCENES[:2]:
        objects = scene_objects(count, seed=seed)
        pushes = [_push(objects, angle + 0.3 * k) for k in range(3 if count == 2 else 1)]
        requests.append({"objects": objects, "pushes": pushes, "table_z": 0.0})
    with httpx.Client(timeout=60) as client:
        answers = [post(client, f"{url}/v1/rollout", body) for body in requests]
    for (status, answer), body in zip(answers, requests, strict=True):
        assert status == 200, answer
        assert len(answer["steps"]) == len(body["pushes"])
        # The reference: chained single pushes (not the pipeline's own rollout).
        current = _scene(body["objects"])
        for k, push in enumerate(body["pushes"]):
            step = pipeline.predict(
                current, torch.tensor([push["start"]]), torch.tensor([push["direction"]]), 0.0
            )
            _check_objects(answer["steps"][k]["objects"], step, 0)
            current = step.final
    # The pipeline's ragged rollout of both scenes in one batch gives the same steps.
    scenes = SceneBatch.cat([_scene(b["objects"]) for b in requests])
    starts = [torch.tensor([b["pushes"][min(k, len(b["pushes"]) - 1)]["start"] for b in requests])
              for k in range(3)]  # fmt: skip
    directions = [
        torch.tensor([b["pushes"][min(k, len(b["pushes"]) - 1)]["direction"] for b in requests])
        for k in range(3)
    ]
    steps = pipeline.rollout(scenes, starts, directions, 0.0, push_counts=torch.tensor([3, 1]))
    assert [s.scenes.tolist() for s in steps] == [[0, 1], [0], [0]]
    for k, step in enumerate(steps):
        for row, scene in enumerate(step.scenes.tolist()):
            _check_objects(answers[scene][1]["steps"][k]["objects"], step, row)
