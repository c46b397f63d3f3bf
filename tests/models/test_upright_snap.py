"""Near-upright objects in the compiled kernels (RepulsionConfig.upright_snap, UPRIGHT_SNAP):
tilted by θ with θ‖a‖ ≤ the snap they are handled as upright, and the answers agree with the torch
path on the real, tilted geometry within the snap; more tilted scenes still go to torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sqpd.models import upright_kernel
from sqpd.models.configs import UPRIGHT_SNAP
from sqpd.models.measure_kernel import measure_upright
from sqpd.models.measurement import PenetrationMeasure
from sqpd.models.penetration import measure_penetration
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.repulsion import RepulsionConfig, repulse
from sqpd.models.repulsion_kernel import _swing_upright, evaluate_upright
from sqpd.models.scene_builder import tilted_scenes
from tests.models.kernel_cases import scenes, torch_path

F64 = torch.float64
#: A settled MuJoCo pose's tilt (data/push: 1e-5 to 2.2e-5 rad) and a robot estimate's.
SETTLED_TILT = 2e-5
ESTIMATED_TILT = 5e-4


@pytest.fixture(autouse=True)
def serial_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(upright_kernel, "PARALLEL_MIN_SCENES", 10**9)


def tilt_of(quaternions: torch.Tensor) -> torch.Tensor:
    """Angle of each z-axis from ±e_z, radians."""
    return torch.acos(quaternion_to_matrix(quaternions)[..., 2, 2].abs().clamp(max=1.0))


@pytest.mark.parametrize("flip", [False, True])
def test_the_swing_is_the_nearest_upright_rotation(flip: bool) -> None:
    scene = tilted_scenes(scenes(1, 4, seed=3), 1e-3, seed=4)
    if flip:  # upside down: the nearer axis is −e_z
        x, y, z, w = scene.quaternions.unbind(-1)
        scene = scene.with_poses(scene.positions, torch.stack((w, -z, y, -x), -1))
    rotations = quaternion_to_matrix(scene.quaternions)[0].numpy()
    for r in rotations:
        snapped = r.copy()
        assert _swing_upright(snapped, 0.1, 1e-4)  # 1 mrad · 0.1 m = 0.1 mm: within
        assert snapped[0, 2] == snapped[1, 2] == snapped[2, 0] == snapped[2, 1] == 0
        assert snapped[2, 2] == (-1.0 if flip else 1.0)
        np.testing.assert_allclose(snapped @ snapped.T, np.eye(3), atol=1e-12)
        # The turn between them is the tilt itself (the minimal one), 1 mrad.
        turn = np.arccos(np.clip((np.trace(snapped.T @ r) - 1) / 2, -1, 1))
        assert turn == pytest.approx(1e-3, rel=1e-6)
        untouched = r.copy()
        assert not _swing_upright(untouched, 0.2, 1e-4)  # 1 mrad · 0.2 m = 0.2 mm: beyond
        np.testing.assert_array_equal(untouched, r)


def test_settled_tilts_take_the_kernel_and_agree_with_the_torch_path(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    config = RepulsionConfig()
    for tilt in (SETTLED_TILT, ESTIMATED_TILT):
        upright = scenes(6, 4, seed=11)
        scene = tilted_scenes(upright, tilt, seed=12)
        radius = scene.sizes.norm(dim=-1)[scene.mask]
        tolerance = torch.full((6,), config.tolerance, dtype=F64)
        if not bool((tilt * radius <= config.upright_snap).all()):
            scene = scene.select(slice(0, 1))  # keep a scene whose objects all qualify
        b = scene.num_scenes
        kernel = upright_kernel.repulse_upright_surface(
            scene, config, config.balance, tolerance[:b].clamp_min(0.005), tolerance[:b]
        )
        assert kernel is not None, f"tilt {tilt}: the compiled path"
        reference = torch_path(scene, config, monkeypatch)
        ours = repulse(scene, config)
        assert torch.equal(ours.positions, kernel.positions)  # repulse took the kernel
        # The same steps and depths up to the snap. The poses: the descent amplifies the
        # surfaces' ≤ 0.1 mm change about tenfold (measured: 25 µm at the settled tilt, whose
        # surfaces move ≤ 3 µm; 0.47 mm at 0.5 mrad, ≤ 70 µm), within the 1 mm tolerance.
        assert torch.equal(ours.iterations, reference.iterations)
        assert torch.equal(ours.converged, reference.converged)
        moved_by_snap = float((tilt * radius).max())
        assert (ours.max_depth - reference.max_depth).abs().max() <= moved_by_snap
        offset = float((ours.positions - reference.positions).abs().max())
        assert offset <= (UPRIGHT_SNAP if tilt == SETTLED_TILT else config.tolerance)
        # The answer keeps the input's tilt: only yaw and xy changed.
        torch.testing.assert_close(
            tilt_of(ours.quaternions)[scene.mask], tilt_of(scene.quaternions)[scene.mask]
        )
        # On the real (tilted) geometry nothing is deeper than the tolerance plus the snap.
        check = PenetrationMeasure(0.001, upright_snap=0.0)
        left = check(scene.with_poses(ours.positions, ours.quaternions)).max_depth
        assert float(left.max()) <= config.tolerance + UPRIGHT_SNAP


def test_the_measurement_and_gradient_of_settled_tilts_agree_with_torch() -> None:
    scene = tilted_scenes(scenes(4, 4, seed=21), SETTLED_TILT, seed=22)
    kernel = measure_upright(scene, 0.002)
    assert kernel is not None
    reference = measure_penetration(scene, 0.002)
    assert (kernel.max_depth - reference.max_depth).abs().max() <= UPRIGHT_SNAP
    # A voxel centre within the snap of a surface may change sides: a few in thousands.
    assert (kernel.ratio - reference.ratio).abs().max() <= 1e-3
    assert (kernel.ratio - reference.ratio).abs().max() < reference.ratio.max()
    evaluation = evaluate_upright(scene, 0.005)
    exact = evaluate_upright(scenes(4, 4, seed=21), 0.005)
    assert (evaluation.deepest - exact.deepest).abs().max() <= UPRIGHT_SNAP


def test_tilts_beyond_the_snap_go_to_torch_and_zero_snaps_nothing() -> None:
    upright = scenes(2, 3, seed=31)
    config = RepulsionConfig()
    tolerance = torch.full((2,), 0.001, dtype=F64)
    beyond = tilted_scenes(upright, 0.01, seed=32)  # 10 mrad: ≥ 0.3 mm for any object here
    assert upright_kernel.repulse_upright_surface(beyond, config, 0.0, tolerance, tolerance) is None
    assert measure_upright(beyond, 0.002) is None
    settled = tilted_scenes(upright, SETTLED_TILT, seed=32)
    assert measure_upright(settled, 0.002) is not None
    assert measure_upright(settled, 0.002, snap=0.0) is None
    off = RepulsionConfig(upright_snap=0.0)
    assert upright_kernel.repulse_upright_surface(settled, off, 0.0, tolerance, tolerance) is None
    with pytest.raises(ValueError, match="upright_snap"):
        RepulsionConfig(upright_snap=-1e-4)
    with pytest.raises(ValueError, match="upright_snap"):
        PenetrationMeasure(upright_snap=-1e-4)
