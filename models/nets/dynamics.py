"""The SE(2)-equivariant dynamics (motion) network of SQPD-Net (thesis §2.5.1), 2D variant.

For each ego object the network reads the scene as seen from the ego's planar frame C (spec
§1.3–1.5, built by :mod:`sqpd.models.nets.dynamics_encoding`) and predicts the ego's planar
motion in its own processed body frame: (Δx, Δy) in metres and Δθ in radians. Because every input is
expressed relative to the ego's SE(2) frame, the prediction is SE(2)-equivariant by construction.

Architecture (the official dimensions, spec §1.6), with ``E`` egos and ``M`` object columns:

* ``ego``: MLP 13→64→128→256 on the ego column ``x[:, :, 0]``;
* ``scene_point``: point-wise MLP 13→64→128→256 (``Conv1d`` with kernel 1, no bias) on every
  column, then every column whose confidence ``x[:, 0, :]`` is 0 is set to −∞ and the columns are
  max-pooled → 256; ``scene_global``: MLP 256→256→256→256 on the pooled feature;
* ``action``: MLP 5→64→128→256 on the push ``a``;
* concatenation [ego, scene, action] = 768;
* ``position_head`` 768→256→256→128→128→64→64→2 → (Δx, Δy);
  ``orientation_head`` of the same shape → 2, L2-normalised to (o₀, o₁), Δθ = atan2(o₀, o₁)
  (the first component plays sin, the second cos).

Every MLP is Linear layers with LeakyReLU(0.2) between them and none after the last one.

Official checkpoint mapping (``motion_module.`` prefix stripped, then this prefix rename; the
layer indices inside each block are the same, Linear/Conv1d layers sit at indices 0, 2, 4, …):

======================================  ======================================
official key                            ours
======================================  ======================================
``net_ego.net.{i}.{weight,bias}``       ``ego.layers.{i}.{weight,bias}``
``net_global_1.net.{i}.weight``         ``scene_point.layers.{i}.weight``
``net_global_2.net.{i}.{weight,bias}``  ``scene_global.layers.{i}.{weight,bias}``
``net_action.net.{i}.{weight,bias}``    ``action.layers.{i}.{weight,bias}``
``net_motion_position.net.{i}.*``       ``position_head.layers.{i}.*``
``net_motion_orientation.net.{i}.*``    ``orientation_head.layers.{i}.*``
======================================  ======================================

(:data:`sqpd.models.official_import.OFFICIAL_KEY_PREFIXES` holds this table.) All shapes are
identical, including the (out, in, 1) Conv1d weights of ``scene_point``.

Implementation: :meth:`DynamicsNetwork.forward` runs each MLP as one ``linear`` per layer on the
rows it acts on (:meth:`Mlp.rows`; the kernel-1 Conv1d as a product on the E·M columns),
without calling the layer modules, and in place where autograd is off: for the few egos of one
push the cost is the number of operations, not the arithmetic. Without autograd it runs
:class:`~sqpd.models.nets.dynamics_inference.InferencePlan` (prepared matrices, the two heads
stacked), and :class:`DynamicsModel` encodes the push and applies the prediction with the
compiled :mod:`~sqpd.models.nets.dynamics_encoding_kernel` (CPU). :meth:`DynamicsModel.predict`
runs under ``torch.inference_mode()``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

from sqpd.models.nets.contact_kernel import MAX_COMPILED_COLUMNS, compiled_contact_features
from sqpd.models.nets.dynamics_contact import CONTACT_DIM, CONTACT_LENGTH_ROWS, contact_features
from sqpd.models.nets.dynamics_encoding import (
    ACTION_DIM,
    FEATURE_DIM,
    DynamicsInputs,
    FrameAdapter,
    apply_prediction,
    encode_push,
)
from sqpd.models.nets.dynamics_encoding_kernel import (
    compiled_apply_prediction,
    compiled_decodes,
    compiled_encode_push,
    compiled_supported,
)
from sqpd.models.nets.dynamics_inference import InferencePlan
from sqpd.models.scene import SceneBatch


@dataclass(frozen=True)
class DynamicsConfig:
    """Dimensions of :class:`DynamicsNetwork`; the defaults are the official 2D model's.

    Each ``*_dims`` tuple lists the output width of every layer of that block (the input width
    follows from the block's input). The output is always 2D: (Δx, Δy) and a 2-vector for Δθ.

    Attributes:
        feature_dim: rows of ``x`` per object column (13, fixed by the encoding).
        action_dim: entries of ``a`` (5, fixed by the encoding).
        ego_dims: ego MLP widths.
        scene_point_dims: point-wise (Conv1d, no bias) MLP widths, applied to every column.
        scene_global_dims: MLP widths after the masked max-pool.
        action_dims: action MLP widths.
        head_hidden_dims: hidden widths of the position and orientation heads (each ends in 2).
        negative_slope: LeakyReLU slope.
        length_scale: lengths (positions, sizes, the push start) are multiplied by this before
            entering the network and the predicted (Δx, Δy) divided by it. 1 for the official
            network (metres); our networks use 10 (decimetres), which puts the inputs near unit
            scale and trains markedly faster. Not a learned parameter.
    """

    feature_dim: int = FEATURE_DIM
    action_dim: int = ACTION_DIM
    ego_dims: tuple[int, ...] = (64, 128, 256)
    scene_point_dims: tuple[int, ...] = (64, 128, 256)
    scene_global_dims: tuple[int, ...] = (256, 256, 256)
    action_dims: tuple[int, ...] = (64, 128, 256)
    head_hidden_dims: tuple[int, ...] = (256, 256, 128, 128, 64, 64)
    negative_slope: float = 0.2
    length_scale: float = 1.0
    contact_features: bool = False

    def __post_init__(self) -> None:
        if not self.length_scale > 0:
            raise ValueError(f"length_scale must be positive, got {self.length_scale}")
        if self.feature_dim != FEATURE_DIM:
            raise ValueError(
                f"feature_dim must be {FEATURE_DIM} (the encoding's rows), got {self.feature_dim}"
            )
        if self.action_dim != ACTION_DIM:
            raise ValueError(f"action_dim must be {ACTION_DIM}, got {self.action_dim}")
        for name in ("ego_dims", "scene_point_dims", "scene_global_dims", "action_dims"):
            dims = getattr(self, name)
            if not isinstance(dims, tuple) or len(dims) == 0:
                raise ValueError(f"{name} must be a non-empty tuple of ints, got {dims!r}")
        for name in (
            "ego_dims",
            "scene_point_dims",
            "scene_global_dims",
            "action_dims",
            "head_hidden_dims",
        ):
            dims = getattr(self, name)
            if not isinstance(dims, tuple) or not all(
                isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in dims
            ):
                raise ValueError(f"{name} must be a tuple of positive ints, got {dims!r}")
        if not 0.0 <= self.negative_slope < 1.0:
            raise ValueError(f"negative_slope must lie in [0, 1), got {self.negative_slope}")

    @property
    def column_dim(self) -> int:
        """Rows the ego and point-wise MLPs read per column: 13, plus 7 contact features."""
        return self.feature_dim + (CONTACT_DIM if self.contact_features else 0)

    @property
    def head_input_dim(self) -> int:
        """Width of the concatenated [ego, scene, action] feature (768 for the defaults)."""
        return self.ego_dims[-1] + self.scene_global_dims[-1] + self.action_dims[-1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DynamicsConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown DynamicsConfig keys {sorted(unknown)}")
        values: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        return cls(**values)


class Mlp(nn.Module):
    """Linear (or Conv1d k=1) layers with LeakyReLU between them, none after the last.

    The layers sit in ``self.layers`` (an ``nn.Sequential``), Linear/Conv1d at indices 0, 2, 4, …
    so the state-dict keys follow the official ``net.{i}`` numbering.

    Args:
        in_dim: input width.
        dims: output width of each layer.
        negative_slope: LeakyReLU slope.
        pointwise: use ``Conv1d(kernel_size=1, bias=False)`` on (E, C, M) inputs instead of
            ``Linear`` on (E, C).
    """

    def __init__(
        self, in_dim: int, dims: Sequence[int], negative_slope: float, pointwise: bool = False
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for k, out in enumerate(dims):
            if k > 0:
                layers.append(nn.LeakyReLU(negative_slope))
            layers.append(
                nn.Conv1d(width, out, 1, bias=False) if pointwise else nn.Linear(width, out)
            )
            width = out
        self.layers = nn.Sequential(*layers)
        self.negative_slope = negative_slope
        self.pointwise = pointwise

    def forward(self, x: Tensor) -> Tensor:
        out: Tensor = self.layers(x)
        return out

    @property
    def linears(self) -> tuple[nn.Module, ...]:
        """The Linear/Conv1d layers (``layers`` 0, 2, 4, …)."""
        return tuple(self.layers)[::2]

    def rows(self, h: Tensor, inplace: bool = False) -> Tensor:
        """The MLP on rows: (R, in_dim) → (R, dims[-1]), one matrix product per layer (a
        Conv1d with kernel 1 is the same product on the rows of its points).

        The layers' parameters are used directly, without calling the layer modules (one
        module call costs about as much as a small product); a layer with forward hooks or
        without a plain ``weight`` parameter (pruning, parametrizations) is called as a module.

        Args:
            h: (R, in_dim) rows.
            inplace: apply the LeakyReLUs in place (only without autograd); the result may
                then be modified in place too.

        Returns:
            (R, dims[-1]) the last layer's output.
        """
        linears = self.linears
        for k, layer in enumerate(linears):
            params = layer._parameters
            weight = params.get("weight")
            fresh = weight is not None and not (layer._forward_hooks or layer._forward_pre_hooks)
            if weight is not None and fresh:
                matrix = weight if weight.ndim == 2 else weight[..., 0]
                h = nn.functional.linear(h, matrix, params.get("bias"))
            else:  # a hook may keep its output: do not change it in place
                h = layer(h[..., None])[..., 0] if self.pointwise else layer(h)
            if k == len(linears) - 1:
                return h if fresh or not inplace else h.clone()
            if inplace and fresh:
                h = nn.functional.leaky_relu_(h, self.negative_slope)
            else:
                h = nn.functional.leaky_relu(h, self.negative_slope)
        return h


class DynamicsNetwork(nn.Module):
    """The dynamics network on encoded inputs; see the module docstring.

    Args:
        config: dimensions (default: the official ones).
    """

    def __init__(self, config: DynamicsConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else DynamicsConfig()
        slope = config.negative_slope
        self.ego = Mlp(config.column_dim, config.ego_dims, slope)
        self.scene_point = Mlp(config.column_dim, config.scene_point_dims, slope, pointwise=True)
        self.scene_global = Mlp(config.scene_point_dims[-1], config.scene_global_dims, slope)
        self.action = Mlp(config.action_dim, config.action_dims, slope)
        head = (*config.head_hidden_dims, 2)
        self.position_head = Mlp(config.head_input_dim, head, slope)
        self.orientation_head = Mlp(config.head_input_dim, head, slope)
        # length_scale on the rows of x (positions 1–3 and sizes 8–10, contact lengths) and on
        # a's start point; not learned and not saved (it comes from the config).
        ls = config.length_scale
        feature_scale = torch.ones(config.column_dim)
        feature_scale[1:4] = feature_scale[8:11] = ls
        if config.contact_features:
            feature_scale[[config.feature_dim + r for r in CONTACT_LENGTH_ROWS]] = ls
        self.feature_scale: Tensor
        self.action_scale: Tensor
        self.register_buffer("feature_scale", feature_scale, persistent=False)
        self.register_buffer("action_scale", torch.tensor([ls, ls, ls, 1.0, 1.0]), persistent=False)
        # The forward without autograd (dynamics_inference), built on first use.
        self._plan: InferencePlan | None = None

    def _apply(self, fn: Any, recurse: bool = True) -> DynamicsNetwork:
        # .to(), .double(), .cuda() may swap the parameters' data in place: plan afresh.
        self._plan = None
        super()._apply(fn, recurse)  # type: ignore[no-untyped-call]
        return self

    def reference_weight(self) -> Tensor:
        """A parameter of the network: its dtype and device are the network's."""
        weight = getattr(self.ego.layers[0], "weight", None)
        return weight if isinstance(weight, Tensor) else next(self.parameters())

    def forward(self, x: Tensor, a: Tensor, contact: Tensor | None = None) -> Tensor:
        """Planar motion of each ego in its processed body frame.

        Args:
            x: (E, 13, M) scene features per ego (column 0 = the ego, row 0 = confidence;
                columns with confidence 0 are ignored by the max-pool).
            a: (E, 5) push per ego: start point (m) and (cos, sin) of the direction, ego frame.
            contact: (E, M, 7) :func:`~sqpd.models.nets.dynamics_contact.contact_features` of
                ``(x, a)`` when computed beforehand (training does it once); None computes them
                when the config asks for them (compiled,
                :mod:`~sqpd.models.nets.contact_kernel`, where autograd is off).

        Returns:
            (E, 3) (Δx, Δy, Δθ): metres, metres, radians. Rows whose columns are all masked
            (padded egos) get a finite but meaningless prediction.
        """
        cfg = self.config
        if x.ndim != 3 or x.shape[1] != cfg.feature_dim or x.shape[2] < 1:
            raise ValueError(f"x must have shape (E, {cfg.feature_dim}, M), got {tuple(x.shape)}")
        if a.ndim != 2 or a.shape != (x.shape[0], cfg.action_dim):
            raise ValueError(
                f"a must have shape ({x.shape[0]}, {cfg.action_dim}), got {tuple(a.shape)}"
            )
        e, _, m = x.shape
        # The point-wise MLP (Conv1d, kernel 1) is one product on the E·M columns as rows.
        columns = x.transpose(1, 2)  # (E, M, 13)
        if cfg.contact_features:
            if contact is None:
                # Without autograd (inference) the compiled features, else torch's (the same
                # up to rounding; training's, and the reference).
                compiled = (not torch.is_grad_enabled() and x.device.type == "cpu"
                            and e * m <= MAX_COMPILED_COLUMNS)  # fmt: skip
                contact = compiled_contact_features(x, a) if compiled else contact_features(x, a)
            columns = torch.cat((columns, contact.to(columns.dtype)), dim=-1)
        columns = columns.contiguous()
        if not torch.is_grad_enabled():
            plan = getattr(self, "_plan", None)  # None too for a network pickled without one
            if plan is None or not plan.current():
                plan = self._plan = InferencePlan.build(self)
            if plan is not None:
                return plan(columns, a)
        if cfg.length_scale != 1.0:
            columns = columns * self.feature_scale
            a = a * self.action_scale
        inplace = not torch.is_grad_enabled()
        ego = self.ego.rows(columns[:, 0], inplace)
        points = self.scene_point.rows(columns.view(e * m, cfg.column_dim), inplace)
        points = points.view(e, m, -1)
        padding = columns[..., :1] == 0  # (E, M, 1)
        points = (
            points.masked_fill_(padding, float("-inf"))
            if inplace
            else points.masked_fill(padding, float("-inf"))
        )
        # Egos without any column (padded ones) pool to −inf: 0 instead (NaN stays NaN).
        pooled = points.amax(dim=1).nan_to_num(nan=float("nan"), posinf=0.0, neginf=0.0)
        scene = self.scene_global.rows(pooled, inplace)
        feature = torch.cat((ego, scene, self.action.rows(a, inplace)), dim=1)
        position = self.position_head.rows(feature, inplace) / cfg.length_scale
        # atan2 of the head's 2-vector: the same angle as of its L2-normalised (o₀, o₁).
        orientation = self.orientation_head.rows(feature, inplace)
        dtheta = torch.atan2(orientation[:, :1], orientation[:, 1:])
        return torch.cat((position, dtheta), dim=1)


@dataclass(frozen=True)
class DynamicsPrediction:
    """Predicted poses after a push, world frame, in the caller's ORIGINAL object axes.

    Attributes:
        positions: (B, N, 3) centres, metres.
        quaternions: (B, N, 4) orientations (x, y, z, w), w ≥ 0; padded objects keep their input.
        delta: (B, N, 3) network output (Δx, Δy, Δθ) in each ego's processed body frame
            (m, m, rad); zero for padded objects.
        inputs: the encoded inputs (processed frames included).
    """

    positions: Tensor
    quaternions: Tensor
    delta: Tensor
    inputs: DynamicsInputs


class DynamicsModel(nn.Module):
    """Scene + push → predicted poses: encoding, network and frame adapter in one module.

    Args:
        network: the dynamics network.
        adapter: how table-relative heights enter the network (identity for our models; the
            imported official network needs ``FrameAdapter(height_offset=0.243)``). It is chosen
            from the checkpoint's sidecar by :func:`sqpd.models.checkpoints.load_dynamics`.
    """

    def __init__(self, network: DynamicsNetwork, adapter: FrameAdapter | None = None) -> None:
        super().__init__()
        self.network = network
        self.adapter = adapter if adapter is not None else FrameAdapter()

    def encode(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> DynamicsInputs:
        """Network inputs for the scene and push (see :func:`encode_push`), on the network's
        device and dtype; compiled (:mod:`~sqpd.models.nets.dynamics_encoding_kernel`) where
        autograd is off and the network and the scene are on the CPU."""
        param = self.network.reference_weight()
        if (not torch.is_grad_enabled() and param.device.type == "cpu"
                and compiled_supported(scene, param.dtype)):  # fmt: skip
            return compiled_encode_push(
                scene, push_start, push_direction, table_z, self.adapter, param.dtype
            )
        inputs = encode_push(
            scene, push_start, push_direction, table_z, adapter=self.adapter, dtype=param.dtype
        )
        return inputs if param.device.type == "cpu" else inputs.to(param.device)

    def decode(self, inputs: DynamicsInputs, delta: Tensor) -> tuple[Tensor, Tensor]:
        """Poses after the network's ``delta`` (:func:`apply_prediction`); compiled
        (:func:`compiled_apply_prediction`) where autograd is off and the inputs are on the
        CPU with their turn basis."""
        if not torch.is_grad_enabled() and compiled_decodes(inputs):
            return compiled_apply_prediction(inputs, delta)
        return apply_prediction(inputs, delta)

    def _predict(
        self,
        scene: SceneBatch,
        push_start: Tensor,
        push_direction: Tensor,
        table_z: Tensor,
        zero_padded: bool = True,
    ) -> tuple[Tensor, Tensor, Tensor, DynamicsInputs]:
        """``(positions (B, N, 3), quaternions (B, N, 4), delta (B·N, 3), inputs)``; the rows
        of padded egos in ``delta`` are 0 if ``zero_padded`` (their poses are the input's in
        any case)."""
        inputs = self.encode(scene, push_start, push_direction, table_z)
        delta = self.network(inputs.x, inputs.a)
        if zero_padded:
            delta = torch.where(inputs.ego_mask.unsqueeze(1), delta, 0.0)
        positions, quaternions = self.decode(inputs, delta)
        device = scene.positions.device
        if positions.device != device:
            positions, quaternions = positions.to(device), quaternions.to(device)
        return positions, quaternions, delta, inputs

    def forward(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> DynamicsPrediction:
        """Predict every object's pose after the push.

        Args:
            scene: B scenes of N objects, world frame.
            push_start: (B, 3) pusher start point, world frame, metres.
            push_direction: (B, 3) push direction, world frame (its horizontal part is used).
            table_z: (B,) table-top height, metres.

        Returns:
            The predicted poses (on the scene's device and dtype) and the raw output.
        """
        positions, quaternions, delta, inputs = self._predict(
            scene, push_start, push_direction, table_z
        )
        b, n = scene.mask.shape
        return DynamicsPrediction(positions, quaternions, delta.reshape(b, n, 3), inputs)

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Inference only (no gradients): ``(positions (B, N, 3), quaternions (B, N, 4))``
        after the push, world frame, original object axes (arguments as :meth:`forward`).

        Runs under ``torch.inference_mode()``; the results are copied out of it (two small
        tensors), so callers may modify them in place or use them in autograd."""
        with torch.inference_mode():
            positions, quaternions, _, _ = self._predict(
                scene, push_start, push_direction, table_z, zero_padded=False
            )
        return positions.clone(), quaternions.clone()

    def warm_up(self) -> None:
        """One small prediction (2 upright boxes) so that the first real call is not slow."""
        dtype = self.network.reference_weight().dtype
        scene = SceneBatch(
            torch.full((1, 2, 3), 0.03, dtype=dtype),
            torch.full((1, 2, 2), 0.2, dtype=dtype),
            torch.tensor([[[0.0, 0.0, 0.03], [0.08, 0.0, 0.03]]], dtype=dtype),
            torch.tensor([[[0.0, 0.0, 0.0, 1.0]] * 2], dtype=dtype),
            torch.ones(1, 2, dtype=torch.bool),
        )
        start = torch.tensor([[-0.08, 0.0, 0.01]], dtype=dtype)
        direction = torch.tensor([[1.0, 0.0, 0.0]], dtype=dtype)
        self.predict(scene, start, direction, torch.zeros(1, dtype=dtype))
