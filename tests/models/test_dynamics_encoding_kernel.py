"""The compiled push encoding and prediction decoding (models/nets/dynamics_encoding_kernel.py)
against the torch reference (dynamics_encoding.encode_push, apply_prediction): equal up to
rounding in float64 on seeded scenes (several B and N, padded slots, box-like exponents,
objects lying on their sides and upside down, yaws near ±π), the same errors for bad pushes,
and DynamicsModel.predict, which takes them without autograd, predicts what the torch path
predicts."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
import torch
from torch import Tensor

from sqpd.models.checkpoints import load_dynamics
from sqpd.models.nets import dynamics
from sqpd.models.nets.dynamics_encoding import (
    DynamicsInputs,
    FrameAdapter,
    apply_prediction,
    encode_push,
)
from sqpd.models.nets.dynamics_encoding_kernel import (
    compiled_apply_prediction,
    compiled_encode_push,
)
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import BUNDLED_WEIGHTS

F64 = torch.float64


def pushes(batch: int, seed: int) -> tuple[Tensor, Tensor, Tensor]:
    """Starts, directions (with a vertical part, which the encoding drops) and table heights."""
    rng = np.random.default_rng(seed)
    start = np.concatenate((rng.uniform(-0.15, 0.15, (batch, 2)), np.full((batch, 1), 0.02)), 1)
    direction = rng.normal(size=(batch, 3))
    table = rng.uniform(-0.1, 0.3, batch)
    return (torch.tensor(start, dtype=F64), torch.tensor(direction, dtype=F64),
            torch.tensor(table, dtype=F64))  # fmt: skip


def flipped(scene: SceneBatch, seed: int) -> SceneBatch:
    """Each object turned by a random multiple of 90° about x or y (lying on a side or upside
    down), then about z by a yaw near ±π, with box-like exponents (e1 = e2) on some objects."""
    rng = np.random.default_rng(seed)
    b, n = scene.mask.shape
    quarter = rng.integers(0, 4, (b, n)) * (math.pi / 2)
    about = rng.integers(0, 2, (b, n))
    half = torch.tensor(quarter / 2, dtype=F64)
    q_tilt = torch.zeros(b, n, 4, dtype=F64)
    q_tilt[..., 3] = half.cos()
    q_tilt[..., 0] = torch.tensor(about == 0, dtype=F64) * half.sin()
    q_tilt[..., 1] = torch.tensor(about == 1, dtype=F64) * half.sin()
    yaw = torch.tensor(math.pi - rng.uniform(0, 1e-6, (b, n)) * rng.choice([-1, 1], (b, n)))
    yaw = torch.where(torch.tensor(rng.uniform(size=(b, n)) < 0.5), yaw, -yaw)
    q_yaw = torch.stack((torch.zeros_like(yaw), torch.zeros_like(yaw),
                         (yaw / 2).sin(), (yaw / 2).cos()), -1).to(F64)  # fmt: skip
    # q_yaw ⊗ q_tilt, only x/y tilts: written out
    x1, y1, z1, w1 = q_yaw.unbind(-1)
    x2, y2, z2, w2 = q_tilt.unbind(-1)
    q = torch.stack((
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ), -1)  # fmt: skip
    exponents = scene.exponents.clone()
    box = torch.tensor(rng.uniform(size=(b, n)) < 0.5)
    exponents[..., 1] = torch.where(box, exponents[..., 0] + 0.004, exponents[..., 1])
    return SceneBatch(scene.sizes, exponents, scene.positions, q, scene.mask)


def tilted(scene: SceneBatch, seed: int) -> SceneBatch:
    """Random, unnormalised orientations."""
    rng = np.random.default_rng(seed)
    q = torch.tensor(rng.normal(size=(*scene.mask.shape, 4)), dtype=F64)
    return scene.with_poses(scene.positions, q)


def assert_inputs_equal(ours: DynamicsInputs, reference: DynamicsInputs, atol: float) -> None:
    for field in fields(DynamicsInputs):
        mine, theirs = getattr(ours, field.name), getattr(reference, field.name)
        assert isinstance(mine, Tensor), field.name
        assert isinstance(theirs, Tensor), field.name
        assert mine.dtype == theirs.dtype, field.name
        assert mine.shape == theirs.shape, field.name
        if mine.dtype == torch.bool:
            assert torch.equal(mine, theirs), field.name
        else:
            torch.testing.assert_close(mine, theirs, atol=atol, rtol=0.0, msg=field.name)


CASES = [(1, 1), (1, 4), (3, 2), (4, 6), (8, 5)]


@pytest.mark.parametrize(("batch", "slots"), CASES)
@pytest.mark.parametrize("kind", ["upright", "flipped", "tilted"])
def test_encoding_and_decoding_equal_the_torch_ones_in_float64(
    batch: int, slots: int, kind: str
) -> None:
    for seed in range(4):
        spec = SceneSpec(min_objects=1, max_objects=slots, penetration=None)
        scene = random_scenes(batch, spec, seed, dtype=F64)  # padded: 1–N objects of N slots
        if kind == "flipped":
            scene = flipped(scene, seed)
        elif kind == "tilted":
            scene = tilted(scene, seed)
        start, direction, table = pushes(batch, seed)
        adapter = FrameAdapter(0.243) if seed % 2 else None
        reference = encode_push(scene, start, direction, table, adapter, dtype=F64)
        ours = compiled_encode_push(scene, start, direction, table, adapter, dtype=F64)
        assert_inputs_equal(ours, reference, atol=1e-12)
        # The same canonical frames (exact tables), and padded egos' rows exactly zero.
        assert torch.equal(ours.axes, reference.axes)
        assert not ours.x[~ours.ego_mask].any()
        assert not ours.a[~ours.ego_mask].any()
        delta = torch.tensor(np.random.default_rng(seed).normal(size=(batch * slots, 3)))
        for p_ours, p_ref in zip(
            compiled_apply_prediction(ours, delta), apply_prediction(reference, delta), strict=True
        ):
            assert p_ours.dtype == p_ref.dtype
            torch.testing.assert_close(p_ours, p_ref, atol=1e-12, rtol=0.0)


def test_box_like_objects_take_the_most_vertical_axis_as_z() -> None:
    """e1 ≈ e2: a box lying on its side gets the world-vertical axis as processed z (and the
    same frame as the reference), a cylinder (e1 ≠ e2) keeps its own z-axis."""
    half = math.pi / 4
    lying = torch.tensor([[[math.sin(half), 0.0, 0.0, math.cos(half)]] * 2], dtype=F64)
    scene = SceneBatch(
        torch.tensor([[[0.01, 0.02, 0.03]] * 2], dtype=F64),
        torch.tensor([[[0.5, 0.505], [0.5, 1.0]]], dtype=F64),
        torch.tensor([[[0.0, 0.0, 0.02], [0.1, 0.0, 0.02]]], dtype=F64),
        lying,
        torch.ones(1, 2, dtype=torch.bool),
    )
    start, direction = torch.tensor([[-0.1, 0.0, 0.01]], dtype=F64), torch.tensor([[1.0, 0, 0]])
    ours = compiled_encode_push(scene, start, direction, 0.0, dtype=F64)
    reference = encode_push(scene, start, direction, 0.0, dtype=F64)
    assert_inputs_equal(ours, reference, atol=1e-12)
    # Box: the original y axis (size 0.02) is vertical after the turn about x; cylinder: z.
    assert ours.sizes[0, 0, 2] == 0.02
    assert ours.sizes[0, 1, 2] == 0.03
    assert float(ours.rotation[0, 0, 2, 2]) == pytest.approx(1.0)


def test_float32_and_number_table_and_shapes() -> None:
    scene = random_scenes(3, SceneSpec(min_objects=2, max_objects=4, penetration=None), 2)
    start, direction, _ = pushes(3, 2)
    start, direction = start.float(), direction.float()
    ours = compiled_encode_push(scene, start, direction, 0.05)
    reference = encode_push(scene, start, direction, 0.05)
    assert ours.x.dtype == torch.float32
    assert ours.a.dtype == torch.float32
    assert_inputs_equal(ours, reference, atol=1e-6)
    delta = torch.randn(12, 3, generator=torch.Generator().manual_seed(0)).reshape(3, 4, 3)
    for p_ours, p_ref in zip(
        compiled_apply_prediction(ours, delta), apply_prediction(reference, delta), strict=True
    ):
        assert p_ours.dtype == torch.float32
        torch.testing.assert_close(p_ours, p_ref, atol=1e-6, rtol=0.0)
    with pytest.raises(ValueError, match="delta must have shape"):
        compiled_apply_prediction(ours, delta[:2])


def test_bad_pushes_raise_the_reference_errors() -> None:
    scene = random_scenes(2, SceneSpec(min_objects=1, max_objects=3, penetration=None), 1)
    start, direction, table = pushes(2, 1)
    bad_start, bad_direction = start.clone(), direction.clone()
    bad_start[1, 0] = float("nan")
    bad_direction[0, 2] = float("inf")
    vertical = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=F64)
    cases = [
        ((bad_start, direction, table), "push_start must be finite"),
        ((start, bad_direction, table), "push_direction must be finite"),
        ((start, direction, torch.tensor([0.0, float("inf")])), "table_z must be finite"),
        ((bad_start, bad_direction, table), "push_start must be finite"),
        ((start, vertical, table), "push_direction must have a horizontal component"),
        ((start[:1], direction, table), "push_start must have shape"),
        ((start, direction[:, :2], table), "push_direction must have shape"),
        ((start, direction, torch.zeros(3)), "table_z must have shape"),
    ]
    for (s, d, t), message in cases:
        for encode in (encode_push, compiled_encode_push):
            with pytest.raises(ValueError, match=message):
                encode(scene, s, d, t)
    big = start * 1e308  # finite, but their sum overflows: still accepted
    ours = compiled_encode_push(scene, big, direction, 0.0, dtype=F64)
    torch.testing.assert_close(
        ours.a, encode_push(scene, big, direction, 0.0, dtype=F64).a, equal_nan=True
    )


def test_predict_takes_the_compiled_path_and_agrees_with_torch(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    model = load_dynamics(BUNDLED_WEIGHTS / "dynamics")
    spec = SceneSpec(min_objects=1, max_objects=4, penetration=None)
    scene = flipped(random_scenes(5, spec, 3, dtype=F64), 3).to(torch.float32)
    start, direction, table = (t.float() for t in pushes(5, 3))
    calls: list[str] = []

    def counting(name: str, original: object) -> object:
        def wrapped(*args: object) -> object:
            calls.append(name)
            return original(*args)  # type: ignore[operator]

        return wrapped

    for name in ("compiled_encode_push", "compiled_apply_prediction"):
        monkeypatch.setattr(dynamics, name, counting(name, getattr(dynamics, name)))
    positions, quaternions = model.predict(scene, start, direction, table)
    assert calls == ["compiled_encode_push", "compiled_apply_prediction"]
    # Autograd on: the torch encoding and decoding (and contact features).
    reference = model(scene, start, direction, table)
    assert calls == ["compiled_encode_push", "compiled_apply_prediction"]
    torch.testing.assert_close(positions, reference.positions.detach(), atol=2e-6, rtol=0.0)
    torch.testing.assert_close(quaternions, reference.quaternions.detach(), atol=2e-6, rtol=0.0)
