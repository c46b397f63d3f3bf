"""The dynamics network's forward without autograd, from matrices prepared once.

:meth:`~sqpd.models.nets.dynamics.DynamicsNetwork.forward` on the few egos of one push costs
the number of operations, not the arithmetic (E = 4 egos, M = 4 columns: ~26 products of a
handful of rows). Without autograd it runs this plan instead, which gives the same numbers up to
float32 rounding with fewer and cheaper operations:

* every layer's weight is stored transposed and contiguous, (in, out): ``addmm`` on it skips
  ``linear``'s transpose and dispatch and takes the faster of the BLAS layouts;
* the length scale is folded into the weights it meets: the first layers of the ego and
  point-wise MLPs take the scaled feature rows, the action MLP's the scaled push start, and
  the position head's last layer divides by it;
* the position and orientation heads (same input, same shapes) run as one stacked product per
  layer: the first as one ``addmm`` on the two first layers side by side, the others as one
  ``baddbmm`` over the two heads;
* the max-pool's mask is applied only when a column is padded.

The plan is built from the parameters on first use and rebuilt when any of them changes
(another tensor, its storage, or an in-place update: the version counter); networks with hooks
or parametrised layers are not planned (:meth:`InferencePlan.build` returns None) and run the
modules' path.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
from torch import Tensor, nn

#: The network's MLPs, in plan order.
_MLPS = ("ego", "scene_point", "scene_global", "action", "position_head", "orientation_head")
#: One layer: (in, out) weight, (out,) bias or None.
_Layer = tuple[Tensor, Tensor | None]
#: A module or parameter where it sits: (container, key, object).
_Place = tuple[dict[str, Any], str, Any]


class PlannedNetwork(Protocol):
    """What a plan reads of a :class:`~sqpd.models.nets.dynamics.DynamicsNetwork` (which
    imports this module): its config (``negative_slope``, ``length_scale``), the length-scale
    buffers, and the MLPs :data:`_MLPS` among its modules, each with its ``layers``."""

    config: Any
    feature_scale: Tensor
    action_scale: Tensor
    _modules: dict[str, nn.Module | None]
    _buffers: dict[str, Tensor | None]


def _mlp(network: PlannedNetwork, name: str) -> nn.Module:
    mlp = network._modules[name]
    assert mlp is not None
    return mlp


def _linear_layers(network: PlannedNetwork, name: str) -> list[_Place]:
    """The Linear/Conv1d layers (``layers`` 0, 2, 4, …) of the MLP ``name``, where they sit."""
    sequential = _mlp(network, name)._modules["layers"]
    assert sequential is not None
    modules = sequential._modules
    return [(modules, key, layer) for key, layer in list(modules.items())[::2]]


def _plannable(layer: nn.Module) -> bool:
    """A layer the plan can read as a plain product: a ``weight`` parameter, no hooks."""
    weight = layer._parameters.get("weight")
    return weight is not None and not (layer._forward_hooks or layer._forward_pre_hooks)


def _prepared(layers: list[_Place], scale: Tensor | None = None) -> list[_Layer]:
    """An MLP's layers as ((in, out) weight, bias); ``scale`` (in,) multiplies the first
    layer's inputs."""
    out: list[_Layer] = []
    for k, (_, _, layer) in enumerate(layers):
        weight = layer._parameters["weight"]
        assert weight is not None
        matrix = weight.detach() if weight.ndim == 2 else weight.detach()[..., 0]
        if k == 0 and scale is not None:
            matrix = matrix * scale
        bias = layer._parameters.get("bias")
        out.append((matrix.t().contiguous(), None if bias is None else bias.detach().clone()))
    return out


def _rows(layers: list[_Layer], h: Tensor, slope: float) -> Tensor:
    """The MLP on (R, in) rows, LeakyReLU in place between the layers."""
    last = len(layers) - 1
    for k, (matrix, bias) in enumerate(layers):
        h = torch.mm(h, matrix) if bias is None else torch.addmm(bias, h, matrix)
        if k < last:
            h = nn.functional.leaky_relu_(h, slope)
    return h


class InferencePlan:
    """The network's forward without autograd (module docstring). Build with :meth:`build`.

    Attributes:
        key: the parameters, storages and versions the plan was built from.
    """

    def __init__(self, network: PlannedNetwork) -> None:
        mlps = {name: _linear_layers(network, name) for name in _MLPS}
        located = [place for name in _MLPS for place in mlps[name]]
        self.layers: tuple[nn.Module, ...] = tuple(layer for _, _, layer in located)
        # Every module, parameter and setting read, where it sits, and the parameters'
        # versions: the plan is current while each is where it was, unchanged.
        modules: list[_Place] = [(network._modules, name, _mlp(network, name)) for name in _MLPS]
        modules.append((network.__dict__, "config", network.config))
        params: list[_Place] = [
            (layer._parameters, name, layer._parameters.get(name))
            for layer in self.layers
            for name in ("weight", "bias")
        ]
        params += [
            (network._buffers, name, network._buffers.get(name))
            for name in ("feature_scale", "action_scale")
        ]
        self.places: tuple[_Place, ...] = (*modules, *located, *params)
        self.tensors = tuple(p for _, _, p in params if p is not None)
        self.versions = [p._version for p in self.tensors]
        cfg = network.config
        self.slope = cfg.negative_slope
        with torch.no_grad():
            self.ego = _prepared(mlps["ego"], network.feature_scale)
            self.point = _prepared(mlps["scene_point"], network.feature_scale)
            self.scene = _prepared(mlps["scene_global"])
            self.action = _prepared(mlps["action"], network.action_scale)
            position = _prepared(mlps["position_head"])
            orientation = _prepared(mlps["orientation_head"])
            (w_p, b_p), (w_o, b_o) = position[0], orientation[0]
            assert b_p is not None
            assert b_o is not None
            self.head_first = (torch.cat((w_p, w_o), 1), torch.cat((b_p, b_o)))
            self.head_width = w_p.shape[1]
            self.heads: list[tuple[Tensor, Tensor]] = []
            for k, ((w_p, b_p), (w_o, b_o)) in enumerate(
                zip(position[1:], orientation[1:], strict=True)
            ):
                assert b_p is not None
                assert b_o is not None
                if k == len(position) - 2:  # (Δx, Δy) / length_scale
                    w_p, b_p = w_p / cfg.length_scale, b_p / cfg.length_scale
                self.heads.append((torch.stack((w_p, w_o)), torch.stack((b_p, b_o)).unsqueeze(1)))

    @classmethod
    def build(cls, network: PlannedNetwork) -> InferencePlan | None:
        """The plan of ``network``'s current parameters, or None if a layer has hooks or no
        plain weight."""
        layers = [layer for name in _MLPS for _, _, layer in _linear_layers(network, name)]
        if not all(_plannable(layer) for layer in layers):
            return None
        return cls(network)

    def current(self) -> bool:
        """Whether the plan still describes its network: the same modules and parameters in
        place, none updated in place (version counters), no hooks added."""
        for layer in self.layers:
            if layer._forward_hooks or layer._forward_pre_hooks:
                return False
        if not all(place.get(key) is obj for place, key, obj in self.places):
            return False
        return [p._version for p in self.tensors] == self.versions

    def __call__(self, columns: Tensor, a: Tensor) -> Tensor:
        """(E, 3) (Δx, Δy, Δθ) from ``columns`` (E, M, C) (the rows of x, then the contact
        features; unscaled) and ``a`` (E, 5), as ``DynamicsNetwork.forward``."""
        e, m, c = columns.shape
        slope = self.slope
        ego = _rows(self.ego, columns[:, 0], slope)
        points = _rows(self.point, columns.view(e * m, c), slope).view(e, m, -1)
        # A padded column (confidence 0) is −∞ in the pool; on the CPU numpy tells whether any
        # is, cheaper than a masked_fill_ of none.
        if not columns.is_cpu or not columns.numpy()[:, :, 0].all():
            points = points.masked_fill_(columns[..., :1] == 0, float("-inf"))
        # Egos without any column (padded ones) pool to −inf: 0 instead (NaN stays NaN).
        pooled = points.amax(dim=1).nan_to_num_(nan=float("nan"), posinf=0.0, neginf=0.0)
        scene = _rows(self.scene, pooled, slope)
        feature = torch.cat((ego, scene, _rows(self.action, a, slope)), dim=1)
        matrix, bias = self.head_first
        h = nn.functional.leaky_relu_(torch.addmm(bias, feature, matrix), slope)
        h = h.view(e, 2, self.head_width).transpose(0, 1)  # (2, E, width): the two heads
        last = len(self.heads) - 1
        for k, (matrix, bias) in enumerate(self.heads):
            h = torch.baddbmm(bias, h, matrix)
            if k < last:
                h = nn.functional.leaky_relu_(h, slope)
        # atan2 of the orientation head's 2-vector: the angle of its L2-normalised (o₀, o₁).
        return torch.cat((h[0], torch.atan2(h[1, :, :1], h[1, :, 1:])), dim=1)
