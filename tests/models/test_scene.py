"""SceneBatch's value checks: the real objects are checked, the padded slots are not."""

from __future__ import annotations

import pytest
import torch

from sqpd.models.scene import SceneBatch


def _batch(dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    return {
        "sizes": torch.full((2, 3, 3), 0.03, dtype=dtype),
        "exponents": torch.full((2, 3, 2), 0.5, dtype=dtype),
        "positions": torch.zeros(2, 3, 3, dtype=dtype),
        "quaternions": torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).expand(2, 3, 4).clone(),
        "mask": torch.tensor([[True, True, False], [True, False, False]]),
    }


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("sizes", float("nan"), "sizes must be finite"),
        ("sizes", 0.0, "sizes must be positive"),
        ("exponents", float("inf"), "exponents must be finite"),
        ("exponents", 2.5, "exponents must lie in"),
        ("exponents", 0.05, "exponents must lie in"),
        ("positions", float("-inf"), "positions must be finite"),
        ("quaternions", float("nan"), "quaternions must be finite"),
        ("quaternions", 0.0, "quaternions must be non-zero"),
    ],
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_a_real_objects_bad_value_is_refused_and_named(
    field: str, value: float, message: str, dtype: torch.dtype
) -> None:
    parts = _batch(dtype)
    parts[field][1, 0] = value  # scene 1's only real object
    with pytest.raises(ValueError, match=message):
        SceneBatch(**parts)


def test_padded_slots_are_not_checked() -> None:
    parts = _batch()
    for field in ("sizes", "exponents", "positions", "quaternions"):
        parts[field][0, 2] = float("nan")
        parts[field][1, 1:] = 0.0
    scene = SceneBatch(**parts)
    assert scene.counts.tolist() == [2, 1]


def test_with_poses_checks_the_new_poses_only() -> None:
    scene = SceneBatch(**_batch())
    bad = scene.positions.clone()
    bad[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="positions must be finite"):
        scene.with_poses(bad, scene.quaternions)
    bad[0, 1, 2] = 0.0
    bad[1, 2] = float("nan")  # padding
    assert scene.with_poses(bad, scene.quaternions).positions is bad


def test_tiny_but_nonzero_quaternions_are_taken() -> None:
    parts = _batch(torch.float64)
    parts["quaternions"][0, 0] = torch.tensor([0.0, 0.0, 0.0, 2e-6], dtype=torch.float64)
    SceneBatch(**parts)
    parts["quaternions"][0, 0, 3] = 4e-7
    with pytest.raises(ValueError, match="non-zero"):
        SceneBatch(**parts)
