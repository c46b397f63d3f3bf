"""The push encoding and the prediction decoding of :mod:`sqpd.models.nets.dynamics_encoding` as
compiled scalar code (numba), for inference.

The torch functions (:func:`~sqpd.models.nets.dynamics_encoding.encode_push` and
:func:`~sqpd.models.nets.dynamics_encoding.apply_prediction`, the reference, and the ones
training and gradients use) are about 30 and 10 small tensor operations, whose dispatch is most
of the time of one prediction's few objects. Here the same arithmetic (the module docstring of
``dynamics_encoding``, steps 1–3 and the prediction) runs as float64 loops over (scene, ego,
column), reading the reference's constant tables (the canonical frames P, their orders and
quaternion products), so that in float64 the two agree up to rounding (tests).
:class:`~sqpd.models.nets.dynamics.DynamicsModel` takes these where autograd is off and the
network and the scene are on the CPU.

Shapes: B scenes, N object slots, E = B·N egos (ego e = b·N + i); metres, radians, quaternions
(x, y, z, w).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.models.depth_kernel import F64, I64, Flags, _jit
from sqpd.models.nets.dynamics_encoding import (
    ACTION_DIM,
    FEATURE_DIM,
    SYMMETRIC_EXPONENT_TOLERANCE,
    DynamicsInputs,
    FrameAdapter,
    _as_batch,
    _constants,
)
from sqpd.models.scene import SceneBatch

_HALF_PI = 1.5707963267948966
#: Error codes of :func:`_encode`, in the order the reference checks them.
_ERRORS = (
    "",
    "push_start must be finite",
    "push_direction must be finite",
    "table_z must be finite",
    "push_direction must have a horizontal component (got a vertical one)",
)
_NUMPY = {torch.float32: np.float32, torch.float64: np.float64}


def _tables() -> tuple[F64, I64, F64]:
    """The reference's canonical tables as arrays: ``(axes (36, 3, 3), order (36, 3),
    axes_product (36, 4, 12))`` (``dynamics_encoding._Constants``)."""
    c = _constants()
    return c.axes.numpy(), c.order.numpy(), c.axes_product.numpy()


@_jit()
def _push_error(start: F64, direction: F64, table: F64) -> int:
    """0, or the index in :data:`_ERRORS` of the first check the pushes fail."""
    b_count = start.shape[0]
    for check in range(3):
        for b in range(b_count):
            if check == 2:
                if not math.isfinite(table[b]):
                    return 3
                continue
            values = start[b] if check == 0 else direction[b]
            for k in range(3):
                if not math.isfinite(values[k]):
                    return check + 1
    for b in range(b_count):
        if not math.sqrt(direction[b, 0] ** 2 + direction[b, 1] ** 2) >= 1e-9:
            return 4
    return 0


@_jit()
def _quotient_atan(num: float, den: float) -> float:
    """atan(num / den), with IEEE division (±π/2 for a zero ``den``, NaN for 0/0)."""
    if den == 0.0:
        if num == 0.0 or math.isnan(num):
            return math.nan
        return math.copysign(_HALF_PI, num) * math.copysign(1.0, den)
    return math.atan(num / den)


@_jit()
def _encode(
    sizes: F64,
    exponents: F64,
    positions: F64,
    quaternions: F64,
    mask: Flags,
    start: F64,
    direction: F64,
    table: F64,
    height_offset: float,
    axes_table: F64,
    order_table: I64,
    axes_product: F64,
    x: NDArray[np.floating],
    a: NDArray[np.floating],
    rotation: F64,
    axes: F64,
    sizes_out: F64,
    yaw: F64,
    basis: F64,
) -> None:
    """Fill the outputs (``x`` (E, 13, N), ``a`` (E, 5) in their dtype; ``rotation``, ``axes``
    (B, N, 3, 3), ``sizes_out`` (B, N, 3), ``yaw`` (B, N), ``basis`` (B, N, 2, 4)) from the
    scene (``sizes`` (B, N, 3), ``exponents`` (B, N, 2), ``positions`` (B, N, 3),
    ``quaternions`` (B, N, 4), ``mask`` (B, N)) and the checked pushes (``start``,
    ``direction`` (B, 3), ``table`` (B,)), as ``encode_push``."""
    b_count, n_count = mask.shape
    unit = np.empty(4)
    r = np.empty((3, 3))
    products = np.empty(12)
    coefficients = np.empty((n_count, 5))  # per ego: m, m cos ψ, m sin ψ, m cos ψ/2, m sin ψ/2
    processed = np.empty((n_count, 4))  # q' of every object
    mapped = np.empty(FEATURE_DIM)
    for b in range(b_count):
        horizontal = math.sqrt(direction[b, 0] ** 2 + direction[b, 1] ** 2)
        dx, dy = direction[b, 0] / horizontal, direction[b, 1] / horizontal
        level = table[b] - height_offset
        # Step 1 and 2: each object's canonical frame, q' and planar yaw.
        for j in range(n_count):
            if mask[b, j]:
                norm = math.sqrt(
                    quaternions[b, j, 0] ** 2
                    + quaternions[b, j, 1] ** 2
                    + quaternions[b, j, 2] ** 2
                    + quaternions[b, j, 3] ** 2
                )
                for k in range(4):  # a zero quaternion gives NaN, as torch's 0 / 0
                    unit[k] = quaternions[b, j, k] / norm if norm != 0.0 else math.nan
            else:  # padded slots may hold anything finite: the identity
                unit[0] = unit[1] = unit[2] = 0.0
                unit[3] = 1.0
            qx, qy, qz, qw = unit[0], unit[1], unit[2], unit[3]
            r[0, 0] = 1.0 - 2.0 * qy * qy - 2.0 * qz * qz
            r[0, 1] = 2.0 * qx * qy - 2.0 * qz * qw
            r[0, 2] = 2.0 * qx * qz + 2.0 * qy * qw
            r[1, 0] = 2.0 * qx * qy + 2.0 * qz * qw
            r[1, 1] = 1.0 - 2.0 * qx * qx - 2.0 * qz * qz
            r[1, 2] = 2.0 * qy * qz - 2.0 * qx * qw
            r[2, 0] = 2.0 * qx * qz - 2.0 * qy * qw
            r[2, 1] = 2.0 * qy * qz + 2.0 * qx * qw
            r[2, 2] = 1.0 - 2.0 * qx * qx - 2.0 * qy * qy
            # k_z: the axis most vertical when box-like, else 2; k_x: the remaining axis most
            # along d (first of equals, as argmax).
            k_z = 2
            if abs(exponents[b, j, 1] - exponents[b, j, 0]) < SYMMETRIC_EXPONENT_TOLERANCE:
                k_z = 0
                for k in range(1, 3):
                    if abs(r[2, k]) > abs(r[2, k_z]):
                        k_z = k
            k_x, best = -1, -1.0
            for k in range(3):
                along = abs(r[0, k] * dx + r[1, k] * dy)
                if k != k_z and (k_x < 0 or along > best):
                    k_x, best = k, along
            code = 12 * k_z + 4 * k_x
            if r[2, k_z] < 0:
                code += 2
            if r[0, k_x] * dx + r[1, k_x] * dy < 0:
                code += 1
            p = axes_table[code]
            for row in range(3):
                for col in range(3):
                    rotation[b, j, row, col] = (
                        r[row, 0] * p[0, col] + r[row, 1] * p[1, col] + r[row, 2] * p[2, col]
                    )
                    axes[b, j, row, col] = p[row, col]
                sizes_out[b, j, row] = sizes[b, j, order_table[code, row]]
            for col in range(12):
                products[col] = (
                    qx * axes_product[code, 0, col]
                    + qy * axes_product[code, 1, col]
                    + qz * axes_product[code, 2, col]
                    + qw * axes_product[code, 3, col]
                )
            for k in range(4):
                processed[j, k] = products[k]
                basis[b, j, 0, k] = products[4 + k]
                basis[b, j, 1, k] = products[8 + k]
            half = _quotient_atan(products[2], products[3])  # ψ / 2
            yaw[b, j] = half * 2.0
            m = 1.0 if mask[b, j] else 0.0
            coefficients[j, 0] = m
            coefficients[j, 1] = math.cos(half * 2.0) * m
            coefficients[j, 2] = math.cos(half * 2.0 - _HALF_PI) * m
            coefficients[j, 3] = math.cos(half) * m
            coefficients[j, 4] = math.cos(half - _HALF_PI) * m
        # Step 3: ego i's columns [i, the others in index order] and its push.
        for i in range(n_count):
            e = b * n_count + i
            c0, c1, s1, c2, s2 = coefficients[i]
            ox, oy = positions[b, i, 0], positions[b, i, 1]
            for c in range(n_count):
                j = i if c == 0 else (c - 1 if c <= i else c)
                u, v = positions[b, j, 0] - ox, positions[b, j, 1] - oy
                px, py = processed[j, 0], processed[j, 1]
                pz, pw = processed[j, 2], processed[j, 3]
                mapped[0] = (1.0 if mask[b, j] else 0.0) * c0
                mapped[1] = u * c1 + v * s1
                mapped[2] = v * c1 - u * s1
                mapped[3] = (positions[b, j, 2] - level) * c0
                mapped[4] = px * c2 + py * s2
                mapped[5] = py * c2 - px * s2
                mapped[6] = pz * c2 - pw * s2
                mapped[7] = pw * c2 + pz * s2
                for k in range(3):
                    mapped[8 + k] = sizes_out[b, j, k] * c0
                mapped[11] = exponents[b, j, 0] * c0
                mapped[12] = exponents[b, j, 1] * c0
                # Quaternions with w ≥ 0, and the confidence m_i m_j on every row.
                sign = mapped[0]
                turned = -sign if mapped[7] < 0 else sign
                for f in range(FEATURE_DIM):
                    x[e, f, c] = mapped[f] * (turned if 4 <= f < 8 else sign)
            u, v = start[b, 0] - ox, start[b, 1] - oy
            a[e, 0] = u * c1 + v * s1
            a[e, 1] = v * c1 - u * s1
            a[e, 2] = (start[b, 2] - level) * c0
            a[e, 3] = dx * c1 + dy * s1
            a[e, 4] = dy * c1 - dx * s1


def _array(t: Tensor) -> F64:
    """A CPU tensor as a contiguous float64 array (no copy when it already is one)."""
    return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)


def compiled_supported(scene: SceneBatch, dtype: torch.dtype) -> bool:
    """Whether :func:`compiled_encode_push` takes this scene and output dtype: a CPU scene of
    float32/float64 tensors, ``x`` and ``a`` in float32 or float64."""
    tensors = (scene.sizes, scene.exponents, scene.positions, scene.quaternions, scene.mask)
    return dtype in _NUMPY and all(t.device.type == "cpu" for t in tensors)


def compiled_encode_push(
    scene: SceneBatch,
    push_start: Tensor,
    push_direction: Tensor,
    table_z: Tensor | float,
    adapter: FrameAdapter | None = None,
    dtype: torch.dtype = torch.float32,
) -> DynamicsInputs:
    """:func:`~sqpd.models.nets.dynamics_encoding.encode_push`, compiled (no autograd), with
    its arguments, checks, errors and results (``turn_basis`` included); the scene on the CPU
    and ``dtype`` float32 or float64 (:func:`compiled_supported`)."""
    b, n = scene.mask.shape
    start = _array(_as_batch("push_start", push_start, (b, 3)))
    direction = _array(_as_batch("push_direction", push_direction, (b, 3)))
    table = _array(_as_batch("table_z", table_z, (b,)))
    error = _push_error(start, direction, table)
    if error:
        raise ValueError(_ERRORS[error])
    mask = scene.mask.numpy()
    axes_table, order_table, axes_product = _tables()
    x = np.empty((b * n, FEATURE_DIM, n), dtype=_NUMPY[dtype])
    a = np.empty((b * n, ACTION_DIM), dtype=_NUMPY[dtype])
    rotation, axes = np.empty((b, n, 3, 3)), np.empty((b, n, 3, 3))
    sizes, yaw, basis = np.empty((b, n, 3)), np.empty((b, n)), np.empty((b, n, 2, 4))
    positions = _array(scene.positions)
    _encode(
        _array(scene.sizes), _array(scene.exponents), positions, _array(scene.quaternions),
        np.ascontiguousarray(mask), start, direction, table,
        adapter.height_offset if adapter is not None else 0.0,
        axes_table, order_table, axes_product, x, a, rotation, axes, sizes, yaw, basis,
    )  # fmt: skip
    return DynamicsInputs(
        x=torch.from_numpy(x),
        a=torch.from_numpy(a),
        ego_mask=scene.mask.reshape(b * n),
        rotation=torch.from_numpy(rotation),
        position=torch.from_numpy(np.array(positions)),  # not a view of the scene's
        axes=torch.from_numpy(axes),
        sizes=torch.from_numpy(sizes),
        planar_yaw=torch.from_numpy(yaw),
        object_mask=scene.mask,
        positions_in=scene.positions,
        quaternions_in=scene.quaternions,
        turn_basis=torch.from_numpy(basis),
    )


@_jit()
def _apply(
    position: F64,
    rotation: F64,
    basis: F64,
    mask: Flags,
    delta: F64,
    positions_out: NDArray[np.floating],
    quaternions_out: NDArray[np.floating],
) -> None:
    """Overwrite the real objects' rows of ``positions_out`` (B, N, 3) and ``quaternions_out``
    (B, N, 4) (the input poses) with the poses after ``delta`` (E, 3), as
    ``apply_prediction``."""
    b_count, n_count = mask.shape
    for b in range(b_count):
        for j in range(n_count):
            if not mask[b, j]:
                continue
            e = b * n_count + j
            dx, dy, half = delta[e, 0], delta[e, 1], 0.5 * delta[e, 2]
            for k in range(3):
                positions_out[b, j, k] = position[b, j, k] + (
                    rotation[b, j, k, 0] * dx + rotation[b, j, k, 1] * dy
                )
            c, s = math.cos(half), math.cos(half - _HALF_PI)
            flip = c * basis[b, j, 0, 3] + s * basis[b, j, 1, 3] < 0
            for k in range(4):
                q = c * basis[b, j, 0, k] + s * basis[b, j, 1, k]
                quaternions_out[b, j, k] = -q if flip else q


def compiled_apply_prediction(inputs: DynamicsInputs, delta: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`~sqpd.models.nets.dynamics_encoding.apply_prediction`, compiled (no autograd),
    for inputs whose ``turn_basis`` is set and whose input poses are float32/float64 CPU
    tensors (:func:`compiled_decodes`).

    Args:
        inputs: the encoding the prediction was made from.
        delta: (B·N, 3) or (B, N, 3) (Δx, Δy, Δθ), m, m, rad.

    Returns:
        ``(positions (B, N, 3), quaternions (B, N, 4))`` in the input poses' dtype; padded
        objects keep their input pose.
    """
    b, n = inputs.object_mask.shape
    if tuple(delta.shape) not in ((b * n, 3), (b, n, 3)):
        raise ValueError(
            f"delta must have shape ({b * n}, 3) or ({b}, {n}, 3), got {tuple(delta.shape)}"
        )
    assert inputs.turn_basis is not None
    positions = inputs.positions_in.detach().numpy().copy()
    quaternions = inputs.quaternions_in.detach().numpy().copy()
    _apply(
        _array(inputs.position), _array(inputs.rotation), _array(inputs.turn_basis),
        np.ascontiguousarray(inputs.object_mask.numpy()),
        _array(delta.cpu()).reshape(b * n, 3), positions, quaternions,
    )  # fmt: skip
    return torch.from_numpy(positions), torch.from_numpy(quaternions)


def compiled_decodes(inputs: DynamicsInputs) -> bool:
    """Whether :func:`compiled_apply_prediction` takes these inputs."""
    poses = (inputs.positions_in, inputs.quaternions_in)
    return inputs.turn_basis is not None and all(
        t.device.type == "cpu" and t.dtype in _NUMPY for t in poses
    )
