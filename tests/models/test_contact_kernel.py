"""The compiled contact features (models/nets/contact_kernel.py) against the torch reference
(dynamics_contact.contact_features): equal up to rounding in float64 on seeded scenes (padding,
tilted and lying objects, pushes that hit, cross and miss), close in float32, and the network
that takes them without autograd predicts what it predicts with torch's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sqpd.models.checkpoints import load_dynamics
from sqpd.models.nets import dynamics
from sqpd.models.nets.contact_kernel import MAX_COMPILED_COLUMNS, compiled_contact_features
from sqpd.models.nets.dynamics_contact import contact_features
from sqpd.models.nets.dynamics_encoding import encode_push
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import BUNDLED_WEIGHTS

F64 = torch.float64


def pushes(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    start = np.concatenate((rng.uniform(-0.15, 0.15, (batch, 2)), np.full((batch, 1), 0.02)), 1)
    direction = np.concatenate((rng.normal(size=(batch, 2)), np.zeros((batch, 1))), 1)
    return torch.tensor(start, dtype=F64), torch.tensor(direction, dtype=F64)


def tilted(scene: SceneBatch, seed: int) -> SceneBatch:
    """Random orientations (lying and upside-down objects among them)."""
    rng = np.random.default_rng(seed)
    q = torch.tensor(rng.normal(size=(*scene.mask.shape, 4)), dtype=F64)
    return scene.with_poses(scene.positions, q)


def test_equal_to_the_torch_features_in_float64() -> None:
    worst = 0.0
    for seed in range(12):
        spec = SceneSpec(min_objects=1, max_objects=6, penetration=(0.0, 0.01))
        scene = random_scenes(4, spec, seed, dtype=F64)  # padded: 1–6 objects of 6 slots
        if seed % 3 == 2:
            scene = tilted(scene, seed)
        start, direction = pushes(4, seed)
        inputs = encode_push(scene, start, direction, torch.zeros(4, dtype=F64), dtype=F64)
        reference = contact_features(inputs.x, inputs.a)
        ours = compiled_contact_features(inputs.x, inputs.a)
        assert ours.dtype == F64
        assert ours.shape == reference.shape
        worst = max(worst, float((ours - reference).abs().max()))
        # Zero where the reference is zero (padding, the ego's own pair rows), nowhere else.
        assert torch.equal(ours == 0, reference == 0)
    assert worst <= 1e-12


def test_close_in_float32_and_the_network_predicts_the_same(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    model = load_dynamics(BUNDLED_WEIGHTS / "dynamics")
    assert model.network.config.contact_features
    scene = random_scenes(3, SceneSpec(min_objects=2, max_objects=4, penetration=None), 5)
    start, direction = pushes(3, 6)
    start, direction, table = start.float(), direction.float(), torch.zeros(3)
    inputs = encode_push(scene, start, direction, table)
    assert inputs.x.shape[0] * inputs.x.shape[2] <= MAX_COMPILED_COLUMNS
    reference = contact_features(inputs.x, inputs.a)
    ours = compiled_contact_features(inputs.x, inputs.a)
    assert ours.dtype == torch.float32
    assert float((ours - reference).abs().max()) <= 1e-5
    original = compiled_contact_features
    called: list[int] = []

    def counting(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        called.append(1)
        return original(x, a)

    monkeypatch.setattr(dynamics, "compiled_contact_features", counting)
    with torch.no_grad():
        compiled = model.network(inputs.x, inputs.a)  # no autograd: the compiled features
    with_torch = model.network(inputs.x, inputs.a)  # autograd on: torch's features
    assert called == [1]
    torch.testing.assert_close(compiled, with_torch.detach(), atol=1e-5, rtol=0)
