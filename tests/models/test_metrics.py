"""Evaluation metrics (thesis §4.2, §4.3)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from scipy.special import gamma
from torch import Tensor

from sqpd.models import metrics
from sqpd.models.geometry import normalized_distance, volume
from sqpd.models.measurement import PenetrationMeasure
from sqpd.models.penetration import measure_penetration
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

F64 = torch.float64
BOX = (0.05, 0.03, 0.04)
SQUARE = (0.04, 0.04, 0.03)
CYLINDER = (0.03, 0.03, 0.05)
E_BOX = (0.2, 0.2)
E_CYL = (0.2, 1.0)


def yaw_quaternion(yaw: float | Tensor) -> Tensor:
    y = torch.as_tensor(yaw, dtype=F64)
    zero = torch.zeros_like(y)
    return torch.stack((zero, zero, torch.sin(y / 2), torch.cos(y / 2)), dim=-1)


def one_object(size: tuple[float, float, float], exps: tuple[float, float]) -> tuple[Tensor, ...]:
    sizes = torch.tensor([[size]], dtype=F64)
    exponents = torch.tensor([[exps]], dtype=F64)
    return sizes, exponents, torch.ones((1, 1), dtype=torch.bool)


def scene(
    sizes: list[tuple[float, float, float]],
    exps: list[tuple[float, float]],
    positions: list[tuple[float, float, float]],
    quaternions: Tensor | None = None,
) -> SceneBatch:
    n = len(sizes)
    q = yaw_quaternion(torch.zeros(n)) if quaternions is None else quaternions
    return SceneBatch(
        torch.tensor([sizes], dtype=F64),
        torch.tensor([exps], dtype=F64),
        torch.tensor([positions], dtype=F64),
        q.reshape(1, n, 4).to(F64),
        torch.ones((1, n), dtype=torch.bool),
    )


# --- position error ----------------------------------------------------------------------------


def test_position_error_is_xy_distance_in_cm() -> None:
    true = torch.tensor([[[0.3, 0.1, 0.05], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]]], dtype=F64)
    pred = true + torch.tensor([[[0.01, 0.0, 0.0], [0.03, 0.04, 0.5], [1.0, 1.0, 1.0]]], dtype=F64)
    mask = torch.tensor([[True, True, False]])
    err = metrics.position_error(pred, true, mask)
    assert err[0, 0].item() == pytest.approx(1.0, abs=1e-12)  # 1 cm shift
    assert err[0, 1].item() == pytest.approx(5.0, abs=1e-12)  # 3-4-5, height ignored
    assert math.isnan(err[0, 2].item())  # padding
    assert metrics.scene_position_error(pred, true, mask).item() == pytest.approx(3.0)


def test_scene_mean_leaves_out_nan_and_gives_nan_for_empty_scenes() -> None:
    values = torch.tensor([[1.0, math.nan, 3.0], [math.nan, math.nan, math.nan]])
    mean = metrics.scene_mean(values)
    assert mean[0].item() == pytest.approx(2.0)
    assert math.isnan(mean[1].item())


# --- yaw symmetry and orientation error ----------------------------------------------------------


def test_yaw_symmetry_classes() -> None:
    sizes = torch.tensor(
        [BOX, SQUARE, CYLINDER, (0.05, 0.03, 0.05), (0.04, 0.0405, 0.03), (0.04, 0.042, 0.03)],
        dtype=F64,
    )
    exps = torch.tensor([E_BOX, E_BOX, E_CYL, E_CYL, E_BOX, E_BOX], dtype=F64)
    period = metrics.yaw_symmetry(sizes, exps)
    expected = [math.pi, math.pi / 2, 0.0, math.pi, math.pi / 2, math.pi]
    assert period.tolist() == pytest.approx(expected)
    # Within the round tolerance a square section is a circle; outside it a rounded square.
    near_round = metrics.yaw_symmetry(torch.tensor(SQUARE, dtype=F64), torch.tensor((0.2, 0.95)))
    rounded_square = metrics.yaw_symmetry(torch.tensor(SQUARE, dtype=F64), torch.tensor((0.2, 0.7)))
    assert near_round.item() == 0.0
    assert rounded_square.item() == pytest.approx(math.pi / 2)


@pytest.mark.parametrize(
    ("size", "exps", "delta_deg", "expected_deg"),
    [
        (BOX, E_BOX, 180.0, 0.0),
        (SQUARE, E_BOX, 90.0, 0.0),
        (SQUARE, E_BOX, 60.0, 30.0),
        (BOX, E_BOX, 90.0, 90.0),
        (BOX, E_BOX, 10.0, 10.0),
        (BOX, E_BOX, -10.0, 10.0),
        (BOX, E_BOX, 350.0, 10.0),
        (BOX, E_BOX, 190.0, 10.0),
        (SQUARE, E_BOX, 100.0, 10.0),
    ],
)
def test_orientation_error_hand_cases(
    size: tuple[float, float, float],
    exps: tuple[float, float],
    delta_deg: float,
    expected_deg: float,
) -> None:
    sizes, exponents, mask = one_object(size, exps)
    true_yaw = 0.7
    true = yaw_quaternion(true_yaw).reshape(1, 1, 4)
    pred = yaw_quaternion(true_yaw + math.radians(delta_deg)).reshape(1, 1, 4)
    err = metrics.orientation_error(pred, true, sizes, exponents, mask)
    assert err.item() == pytest.approx(expected_deg, abs=1e-9)


def test_orientation_error_excludes_cylinders_and_padding() -> None:
    sizes = torch.tensor([[BOX, CYLINDER, BOX]], dtype=F64)
    exps = torch.tensor([[E_BOX, E_CYL, E_BOX]], dtype=F64)
    mask = torch.tensor([[True, True, False]])
    true = yaw_quaternion(torch.zeros(3)).reshape(1, 3, 4)
    pred = yaw_quaternion(torch.tensor([0.1, 1.0, 0.5])).reshape(1, 3, 4)
    err = metrics.orientation_error(pred, true, sizes, exps, mask)
    assert err[0, 0].item() == pytest.approx(math.degrees(0.1))
    assert math.isnan(err[0, 1].item())
    assert math.isnan(err[0, 2].item())
    scene_err = metrics.scene_orientation_error(pred, true, sizes, exps, mask)
    assert scene_err.item() == pytest.approx(math.degrees(0.1))
    only_cylinders = metrics.scene_orientation_error(
        pred, true, sizes, exps, mask & ~torch.eye(3)[0:1].bool()
    )
    assert math.isnan(only_cylinders.item())


def test_orientation_error_uses_the_yaw_of_tilted_objects() -> None:
    sizes, exponents, mask = one_object(BOX, E_BOX)
    tilt = Rotation.from_euler("x", 0.3)
    true = torch.tensor((Rotation.from_euler("z", 0.2) * tilt).as_quat(), dtype=F64)
    pred = torch.tensor((Rotation.from_euler("z", 0.2 + math.radians(10.0)) * tilt).as_quat())
    err = metrics.orientation_error(
        pred.reshape(1, 1, 4), true.reshape(1, 1, 4), sizes, exponents, mask
    )
    assert err.item() == pytest.approx(10.0, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    shape=st.sampled_from([(BOX, E_BOX), (SQUARE, E_BOX), ((0.05, 0.03, 0.05), E_CYL)]),
    true_yaw=st.floats(-math.pi, math.pi),
    delta=st.floats(-math.pi, math.pi),
    k=st.integers(-4, 4),
)
def test_orientation_error_is_invariant_to_the_symmetry_period(
    shape: tuple[tuple[float, float, float], tuple[float, float]],
    true_yaw: float,
    delta: float,
    k: int,
) -> None:
    sizes, exponents, mask = one_object(*shape)
    period = float(metrics.yaw_symmetry(sizes, exponents).item())
    true = yaw_quaternion(true_yaw).reshape(1, 1, 4)
    base = metrics.orientation_error(
        yaw_quaternion(true_yaw + delta).reshape(1, 1, 4), true, sizes, exponents, mask
    ).item()
    shifted = metrics.orientation_error(
        yaw_quaternion(true_yaw + delta + k * period).reshape(1, 1, 4), true, sizes, exponents, mask
    ).item()
    assert shifted == pytest.approx(base, abs=1e-7)
    # It is the distance from Δ to the nearest multiple of the period, at most half of it.
    nearest = min(abs(delta - j * period) for j in range(-3, 4))
    assert base == pytest.approx(math.degrees(nearest), abs=1e-7)
    assert 0.0 <= base <= math.degrees(period) / 2 + 1e-9


# --- workspace grid and flow error ---------------------------------------------------------------


def test_official_workspace_grid() -> None:
    grid = metrics.WorkspaceGrid()
    assert grid.shape == (128, 128, 48)
    small = metrics.WorkspaceGrid((0.0, 0.0, 0.0), (0.01, 0.02, 0.004), 0.004)
    centres = small.centres()
    assert small.shape == (3, 5, 1)
    assert centres.shape == (15, 3)
    assert centres[0].tolist() == pytest.approx([0.002, 0.002, 0.002])
    assert centres[1].tolist() == pytest.approx([0.002, 0.006, 0.002])  # z fastest, then y
    moved = grid.shifted((-0.405, 0.0, -0.243))
    assert moved.lower == pytest.approx((-0.256, -0.256, 0.0))
    assert moved.shape == grid.shape
    with pytest.raises(ValueError, match="voxel_size"):
        metrics.WorkspaceGrid(voxel_size=0.0)
    with pytest.raises(ValueError, match="upper"):
        metrics.WorkspaceGrid((0.0, 0.0, 0.0), (1.0, -1.0, 1.0))


def random_gt(
    num: int, seed: int, voxel: float = 0.005
) -> tuple[SceneBatch, metrics.WorkspaceGrid]:
    true = random_scenes(num, SceneSpec(), seed=seed, dtype=F64)
    return true, metrics.WorkspaceGrid.enclosing(true, voxel_size=voxel, margin=0.01)


def test_flow_error_of_a_perfect_prediction_is_zero() -> None:
    true, grid = random_gt(2, seed=1)
    after = true.positions + torch.tensor([0.02, -0.01, 0.0], dtype=F64)
    err = metrics.flow_error_gt(true, after, true.quaternions, after, true.quaternions, grid)
    assert err.tolist() == [0.0, 0.0]
    # The general (R) path with the predicted objects equal to the true ones agrees.
    copy = true.with_poses(true.positions.clone(), true.quaternions.clone())
    general = metrics.flow_error(true, after, true.quaternions, copy, after, true.quaternions, grid)
    assert general.tolist() == [0.0, 0.0]


def test_flow_error_of_a_one_centimetre_translation_is_one_centimetre() -> None:
    true, grid = random_gt(2, seed=2)
    shift = torch.tensor([0.006, 0.008, 0.0], dtype=F64)  # 1 cm in xy
    pred = true.positions + shift
    err = metrics.flow_error_gt(
        true, true.positions, true.quaternions, pred, true.quaternions, grid
    )
    assert err.tolist() == pytest.approx([1.0, 1.0], abs=1e-9)
    copy = true.with_poses(true.positions.clone(), true.quaternions.clone())
    general = metrics.flow_error(
        true, true.positions, true.quaternions, copy, pred, true.quaternions, grid
    )
    assert general.tolist() == pytest.approx([1.0, 1.0], abs=1e-9)


def _inside_np(
    points: NDArray[np.float64], a: NDArray[np.float64], e: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """f < 1 of eq. 2.1.2, written out directly in numpy (no log space)."""
    r = np.abs(points) / a
    xy = r[:, 0] ** (2 / e[1]) + r[:, 1] ** (2 / e[1])
    inside: NDArray[np.bool_] = xy ** (e[1] / e[0]) + r[:, 2] ** (2 / e[0]) < 1
    return inside


@dataclass(frozen=True)
class _Obj:
    size: NDArray[np.float64]
    exponents: NDArray[np.float64]
    rot_before: NDArray[np.float64]
    pos_before: NDArray[np.float64]
    rot_after: NDArray[np.float64]
    pos_after: NDArray[np.float64]


def _objects(batch: SceneBatch, after: tuple[Tensor, Tensor], s: int) -> list[_Obj]:
    return [
        _Obj(
            batch.sizes[s, n].numpy(),
            batch.exponents[s, n].numpy(),
            Rotation.from_quat(batch.quaternions[s, n].numpy()).as_matrix(),
            batch.positions[s, n].numpy(),
            Rotation.from_quat(after[1][s, n].numpy()).as_matrix(),
            after[0][s, n].numpy(),
        )
        for n in range(batch.max_objects)
        if bool(batch.mask[s, n])
    ]


def _assign(
    x: NDArray[np.float64], objs: list[_Obj]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Owner (deepest object holding each point, −1 for none) and its rigid flow (0 for none)."""
    best = np.full(x.shape[0], -1, dtype=np.int64)
    best_depth = np.full(x.shape[0], np.inf)
    flow = np.zeros_like(x)
    for i, o in enumerate(objs):
        local = (x - o.pos_before) @ o.rot_before  # Rᵀ (x − p), row by row
        inside = _inside_np(local, o.size, o.exponents)
        depth = np.full(x.shape[0], np.inf)
        depth[inside] = normalized_distance(
            torch.from_numpy(local[inside]), torch.from_numpy(o.size), torch.from_numpy(o.exponents)
        ).numpy()
        better = inside & (depth < best_depth)
        best[better], best_depth[better] = i, depth[better]
        flow[better] = (local @ o.rot_after.T + o.pos_after - x)[better]
    return best, flow


def slow_flow_error(
    true_before: SceneBatch,
    true_after: tuple[Tensor, Tensor],
    pred_before: SceneBatch,
    pred_after: tuple[Tensor, Tensor],
    grid: metrics.WorkspaceGrid,
) -> list[float]:
    """The §4.2.2 procedure over every grid voxel, object by object, with scipy rotations."""
    x = grid.centres(F64).numpy()
    result = []
    for s in range(true_before.num_scenes):
        owner, true_flow = _assign(x, _objects(true_before, true_after, s))
        _, pred_flow = _assign(x, _objects(pred_before, pred_after, s))
        keep = owner >= 0
        error = np.linalg.norm(true_flow[keep] - pred_flow[keep], axis=-1)
        result.append(float(error.mean()) * 100.0 if keep.any() else math.nan)
    return result


def test_flow_error_with_rotations_matches_a_slow_reference() -> None:
    true, grid = random_gt(2, seed=3, voxel=0.006)
    g = torch.Generator().manual_seed(0)
    b, n = true.mask.shape
    yaw = torch.rand((b, n), generator=g, dtype=F64) - 0.5
    true_after_q = torch.from_numpy(
        (
            Rotation.from_euler("z", yaw.numpy().reshape(-1, 1))
            * Rotation.from_quat(true.quaternions.reshape(-1, 4).numpy())
        ).as_quat()
    ).reshape(b, n, 4)
    true_after_p = true.positions + 0.03 * (torch.rand((b, n, 3), generator=g, dtype=F64) - 0.5)
    pred_q = torch.from_numpy(
        (
            Rotation.from_euler("xz", 0.2 * np.random.default_rng(0).standard_normal((b * n, 2)))
            * Rotation.from_quat(true_after_q.reshape(-1, 4).numpy())
        ).as_quat()
    ).reshape(b, n, 4)
    pred_p = true_after_p + 0.01 * torch.randn((b, n, 3), generator=g, dtype=F64)
    fast = metrics.flow_error_gt(true, true_after_p, true_after_q, pred_p, pred_q, grid)
    slow = slow_flow_error(true, (true_after_p, true_after_q), true, (pred_p, pred_q), grid)
    assert fast.tolist() == pytest.approx(slow, rel=1e-9)
    assert all(v > 0 for v in slow)

    # R path: recognised objects differ from the true ones (sizes, poses, one object missing),
    # so some voxels lie in no predicted object and others in several.
    sizes = true.sizes * (1 + 0.3 * (torch.rand((b, n, 3), generator=g, dtype=F64) - 0.5))
    mask = true.mask.clone()
    mask[0, 1] = False
    positions = true.positions + 0.01 * torch.randn((b, n, 3), generator=g, dtype=F64)
    pred_before = SceneBatch(sizes, true.exponents, positions, true.quaternions, mask)
    fast_r = metrics.flow_error(true, true_after_p, true_after_q, pred_before, pred_p, pred_q, grid)
    slow_r = slow_flow_error(
        true, (true_after_p, true_after_q), pred_before, (pred_p, pred_q), grid
    )
    assert fast_r.tolist() == pytest.approx(slow_r, rel=1e-9)
    small = metrics.flow_error(
        true, true_after_p, true_after_q, pred_before, pred_p, pred_q, grid, 20_000
    )
    assert small.tolist() == pytest.approx(slow_r, rel=1e-9)  # chunking changes nothing


def test_flow_error_unmatched_voxels_get_zero_predicted_flow() -> None:
    # Two separated boxes both move 2 cm along x; the recognition found only the first.
    true = scene([BOX, SQUARE], [E_BOX, E_BOX], [(0.0, 0.0, 0.04), (0.2, 0.0, 0.03)])
    grid = metrics.WorkspaceGrid.enclosing(true, voxel_size=0.004, margin=0.01)
    after = true.positions + torch.tensor([0.02, 0.0, 0.0], dtype=F64)
    pred_before = SceneBatch(
        true.sizes, true.exponents, true.positions, true.quaternions, torch.tensor([[True, False]])
    )
    err = metrics.flow_error(
        true, after, true.quaternions, pred_before, after, true.quaternions, grid
    )
    voxels = metrics.voxels_inside(true, grid)
    share_missed = float((voxels.slot == 1).double().mean())
    assert 0.0 < share_missed < 1.0
    assert err.item() == pytest.approx(2.0 * share_missed, rel=1e-12)
    # Extra predicted objects outside every true object do not count.
    phantom = scene(
        [BOX, SQUARE, BOX], [E_BOX] * 3, [(0.0, 0.0, 0.04), (0.2, 0.0, 0.03), (0.1, 0.2, 0.04)]
    )
    pred_after = torch.cat((after, torch.tensor([[[0.5, 0.5, 0.5]]], dtype=F64)), dim=1)
    pred_q = torch.cat((true.quaternions, yaw_quaternion(1.0).reshape(1, 1, 4)), dim=1)
    err = metrics.flow_error(true, after, true.quaternions, phantom, pred_after, pred_q, grid)
    assert err.item() == 0.0


@pytest.mark.parametrize("large_first", [False, True])
def test_flow_error_deepest_predicted_object_moves_a_shared_voxel(large_first: bool) -> None:
    # A small true cube moves 1 cm. The prediction holds the cube (moved 1 cm, right) and a
    # large box around it (kept still). Every voxel of the cube is deeper in the large box
    # (farther from its surface), so the large box moves it: error 1 cm, whatever the order.
    small, large = (0.0125, 0.0125, 0.0125), (0.05, 0.05, 0.05)
    true = scene([small], [E_BOX], [(0.0, 0.0, 0.05)])
    grid = metrics.WorkspaceGrid((-0.05, -0.05, 0.0), (0.05, 0.05, 0.1), 0.005)
    shift = torch.tensor([0.01, 0.0, 0.0], dtype=F64)
    after = true.positions + shift
    shapes = [large, small] if large_first else [small, large]
    pred_before = scene(shapes, [E_BOX, E_BOX], [(0.0, 0.0, 0.05)] * 2)
    moves = torch.stack(
        (torch.zeros(3, dtype=F64), shift) if large_first else (shift, torch.zeros(3, dtype=F64))
    )
    pred_after = pred_before.positions + moves
    err = metrics.flow_error(
        true, after, true.quaternions, pred_before, pred_after, pred_before.quaternions, grid
    )
    assert err.item() == pytest.approx(1.0, abs=1e-12)


def test_flow_error_validates_arguments() -> None:
    true, grid = random_gt(2, seed=4)
    with pytest.raises(ValueError, match="true_after_positions"):
        metrics.flow_error_gt(
            true, true.positions[:, :, :2], true.quaternions, true.positions, true.quaternions, grid
        )
    with pytest.raises(ValueError, match="pred_after_quaternions"):
        metrics.flow_error_gt(
            true, true.positions, true.quaternions, true.positions, true.quaternions[:1], grid
        )
    with pytest.raises(ValueError, match="pred_before"):
        metrics.flow_error(
            true,
            true.positions,
            true.quaternions,
            true.select(slice(0, 1)),
            true.positions[:1],
            true.quaternions[:1],
            grid,
        )


# --- penetration ratio ---------------------------------------------------------------------------


def test_penetration_ratio_of_separated_boxes_is_zero() -> None:
    boxes = scene([BOX, BOX], [E_BOX, E_BOX], [(0.0, 0.0, 0.04), (0.1005, 0.0, 0.04)])
    assert metrics.penetration_ratio(boxes, PenetrationMeasure(0.002)).item() == 0.0


def _cap_volume(a: tuple[float, float, float], x0: float, e: float) -> float:
    """Volume of the superquadric (e1 = e2 = e) with x > x0: ∫ section area dx, where the
    section at x is a superellipse of scale s = (1 − |x/a1|^(2/e))^(e/2) and area
    4 a2 a3 s² Γ(1 + e/2)² / Γ(1 + e)."""
    x = np.linspace(x0, a[0], 200_001)
    s = np.clip(1 - np.abs(x / a[0]) ** (2 / e), 0, None) ** (e / 2)
    area = 4 * a[1] * a[2] * s**2 * gamma(1 + e / 2) ** 2 / gamma(1 + e)
    return float(np.sum((area[1:] + area[:-1]) / 2 * np.diff(x)))


@pytest.mark.parametrize("overlap", [0.01, 0.0113, 0.0137])
def test_penetration_ratio_of_a_known_slab(overlap: float) -> None:
    # Box A overlaps box B by a slab of depth `overlap` along x. B is much taller and wider
    # than A, so that over A's section B's face is flat (|y/a2|^(2/e) ≤ 0.5^20 ≈ 1e-6): the
    # shared volume is the cap of A beyond B's face, x > x0.
    e, d = 0.1, 0.002
    a_a, a_b = (0.05, 0.04, 0.03), (0.03, 0.1, 0.1)
    offset = a_a[0] + a_b[0] - overlap
    pair = scene([a_a, a_b], [(e, e), (e, e)], [(0.0, 0.0, 0.03), (offset, 0.01, 0.03)])
    shared = _cap_volume(a_a, offset - a_b[0], e)
    vol = volume(pair.sizes[0], pair.exponents[0]).tolist()
    expected = [shared / vol[0], shared / vol[1]]
    # Nearly the ideal box's slab share: 1 cm of A's 10 cm length is 10 %.
    assert expected[0] == pytest.approx(overlap / (2 * a_a[0]), rel=0.05)
    # Voxel centres sit at (k + 1/2) d in each object's frame, aligned with the slab's faces
    # except the one at x0; counting is off by at most one voxel layer of A's section there:
    # d · 4 a2 a3 of volume (the section's extent in y and z is counted the same way in the
    # numerator and the denominator). As a ratio: that volume over each object's volume.
    layer = d * 4 * a_a[1] * a_a[2]
    ratio = measure_penetration(pair, d).ratio[0].tolist()
    assert ratio[0] == pytest.approx(expected[0], abs=layer / vol[0])
    assert ratio[1] == pytest.approx(expected[1], abs=layer / vol[1])
    percent = metrics.penetration_ratio(pair, PenetrationMeasure(d)).item()
    assert percent == pytest.approx(100 * (ratio[0] + ratio[1]) / 2, rel=1e-12)


def test_penetration_ratio_is_percent_mean_over_objects() -> None:
    scenes = random_scenes(4, SceneSpec(), seed=5, dtype=F64)
    report = measure_penetration(scenes, 0.004)
    expected = [
        100 * float(report.ratio[s][scenes.mask[s]].mean()) for s in range(scenes.num_scenes)
    ]
    assert metrics.penetration_ratio(scenes, PenetrationMeasure(0.004)).tolist() == pytest.approx(
        expected
    )
    with pytest.raises(ValueError, match="voxel_size"):
        PenetrationMeasure(0.0)


def test_per_object_metrics_validate_shapes() -> None:
    pos = torch.zeros((2, 3, 3))
    mask = torch.ones((2, 3), dtype=torch.bool)
    with pytest.raises(ValueError, match="true_positions"):
        metrics.position_error(pos, pos[:, :2], mask)
    with pytest.raises(ValueError, match="mask"):
        metrics.position_error(pos, pos, mask.float())
    q = torch.zeros((2, 3, 4))
    with pytest.raises(ValueError, match="exponents"):
        metrics.orientation_error(q, q, pos, torch.zeros((2, 3, 3)), mask)
    with pytest.raises(ValueError, match="pred_quaternions"):
        metrics.orientation_error(q[..., :3], q, pos, torch.zeros((2, 3, 2)), mask)
