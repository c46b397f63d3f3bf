"""The dynamics network's forward without autograd (models/nets/dynamics_inference.py) against
its forward with autograd (the layers' parameters as they are): equal up to rounding (float32
for the bundled checkpoints, 1e-12 in float64) with and without padded columns, several batch
shapes; the plan follows parameter changes (in place, loaded, replaced, converted) and gives way
to hooks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from sqpd.models.checkpoints import load_dynamics
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import encode_push
from sqpd.models.nets.dynamics_inference import InferencePlan
from sqpd.models.scene_builder import SceneSpec, random_scenes
from tests.helpers import BUNDLED_WEIGHTS

F64 = torch.float64


def network_inputs(batch: int, slots: int, seed: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Encoded pushes of ``batch`` scenes of 1–``slots`` objects (padded columns and egos)."""
    rng = np.random.default_rng(seed)
    spec = SceneSpec(min_objects=1, max_objects=slots, penetration=None)
    scene = random_scenes(batch, spec, seed, dtype=F64)
    start = np.concatenate((rng.uniform(-0.15, 0.15, (batch, 2)), np.full((batch, 1), 0.02)), 1)
    direction = np.concatenate((rng.normal(size=(batch, 2)), np.zeros((batch, 1))), 1)
    inputs = encode_push(scene, torch.tensor(start), torch.tensor(direction), 0.0, dtype=dtype)
    return inputs.x, inputs.a


def he_network(seed: int, contact: bool) -> DynamicsNetwork:
    """A float64 network (length_scale 10) with He-uniform weights and small biases."""
    rng = np.random.default_rng(seed)
    network = DynamicsNetwork(DynamicsConfig(length_scale=10.0, contact_features=contact))
    state = {}
    for key, value in network.state_dict().items():
        bound = math.sqrt(6.0 / value.shape[1]) if value.ndim > 1 else 0.05
        state[key] = torch.from_numpy(rng.uniform(-bound, bound, tuple(value.shape)))
    network.load_state_dict(state)
    return network.double().eval()


def both(network: DynamicsNetwork, x: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
    """(planned, reference): the forward without and with autograd."""
    with torch.no_grad():
        planned = network(x, a)
    assert isinstance(network._plan, InferencePlan)
    reference = network(x, a).detach()  # autograd on: the layers' parameters, not the plan
    return planned, reference


@pytest.mark.parametrize("weights", ["dynamics", "thesis/dynamics"])
def test_the_bundled_checkpoints_predict_the_same(weights: str) -> None:
    network = load_dynamics(BUNDLED_WEIGHTS / weights).network
    padded = 0
    for batch, slots, seed in ((1, 4, 0), (1, 1, 1), (3, 5, 2), (16, 4, 3)):
        x, a = network_inputs(batch, slots, seed, torch.float32)
        padded += int((x[:, 0] == 0).any())
        planned, reference = both(network, x, a)
        assert planned.dtype == torch.float32
        torch.testing.assert_close(planned, reference, atol=1e-5, rtol=1e-5)
    assert padded >= 2  # the pool's mask both applied and skipped
    x, a = network_inputs(1, 4, 0, torch.float32)
    assert bool(x[:, 0].all())  # all columns real: the mask is skipped


@pytest.mark.parametrize("contact", [False, True])
def test_equal_in_float64(contact: bool) -> None:
    network = he_network(0, contact)
    for batch, slots, seed in ((1, 4, 0), (2, 1, 1), (4, 6, 2)):
        x, a = network_inputs(batch, slots, seed, F64)
        planned, reference = both(network, x, a)
        torch.testing.assert_close(planned, reference, atol=1e-12, rtol=1e-12)


def test_the_plan_follows_the_parameters() -> None:
    network = he_network(1, contact=False)
    x, a = network_inputs(2, 4, 5, F64)

    def check() -> None:
        planned, reference = both(network, x, a)
        torch.testing.assert_close(planned, reference, atol=1e-12, rtol=1e-12)

    check()
    first = network._plan
    with torch.no_grad():
        check()
    assert network._plan is first  # unchanged: not rebuilt
    layer = network.position_head.layers[2]
    assert isinstance(layer, nn.Linear)
    with torch.no_grad():
        layer.weight.mul_(3.0)  # in place (as an optimiser step)
    check()
    assert network._plan is not first
    state = {k: v * 0.5 for k, v in network.state_dict().items()}
    network.load_state_dict(state)
    check()
    network.orientation_head.layers[0].bias = nn.Parameter(torch.ones(256, dtype=F64))
    check()
    network.action.layers[0] = nn.Linear(5, 64, dtype=F64)  # a new layer module
    check()
    network.float()
    with torch.no_grad():
        planned = network(x.float(), a.float())
    torch.testing.assert_close(planned, network(x.float(), a.float()), atol=1e-5, rtol=1e-5)


def test_hooks_take_the_modules_path() -> None:
    network = he_network(2, contact=False)
    x, a = network_inputs(1, 3, 0, F64)
    with torch.no_grad():
        before = network(x, a)
    calls: list[int] = []
    layer = network.scene_global.layers[0]
    handle = layer.register_forward_hook(lambda *_: calls.append(1))
    with torch.no_grad():
        hooked = network(x, a)
    assert calls == [1]
    assert network._plan is None
    torch.testing.assert_close(hooked, before, atol=1e-12, rtol=1e-12)
    handle.remove()
    with torch.no_grad():
        network(x, a)
    assert calls == [1]
    assert isinstance(network._plan, InferencePlan)
