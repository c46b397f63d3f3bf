"""A batch of tabletop scenes: superquadric objects with poses, padded to a common count.

Frames and units: poses are in the world (robot base) frame, positions in metres, orientations
as quaternions scalar-last (x, y, z, w). ``mask`` marks the real objects of each scene; padded
entries may hold anything finite and are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.geometry import EXPONENT_MAX, EXPONENT_MIN


def _finite(name: str, value: Tensor) -> None:
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} must be finite (no NaN or inf)")


@dataclass(frozen=True)
class SceneBatch:
    """B scenes of up to N objects each.

    Attributes:
        sizes: (B, N, 3) superquadric half-lengths a1, a2, a3, metres, > 0.
        exponents: (B, N, 2) superquadric exponents e1, e2 in [0.1, 2].
        positions: (B, N, 3) object centres, metres, world frame.
        quaternions: (B, N, 4) orientations (x, y, z, w), world frame; need not be unit.
        mask: (B, N) bool, True for real objects.
    """

    sizes: Tensor
    exponents: Tensor
    positions: Tensor
    quaternions: Tensor
    mask: Tensor

    def __post_init__(self) -> None:
        if self.sizes.ndim != 3 or self.sizes.shape[-1] != 3:
            raise ValueError(f"sizes must have shape (B, N, 3), got {tuple(self.sizes.shape)}")
        b, n = self.sizes.shape[:2]
        expected = {
            "exponents": (self.exponents, (b, n, 2)),
            "positions": (self.positions, (b, n, 3)),
            "quaternions": (self.quaternions, (b, n, 4)),
            "mask": (self.mask, (b, n)),
        }
        for name, (value, shape) in expected.items():
            if tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor, got {self.mask.dtype}")
        dtypes = {t.dtype for t in (self.sizes, self.exponents, self.positions, self.quaternions)}
        if len(dtypes) != 1 or not next(iter(dtypes)).is_floating_point:
            raise ValueError(
                f"sizes, exponents, positions, quaternions must share one float "
                f"dtype, got {sorted(map(str, dtypes))}"
            )
        m = self.mask
        for name in ("sizes", "exponents", "positions", "quaternions"):
            _finite(name, getattr(self, name)[m])
        if bool((self.sizes[m] <= 0).any()):
            raise ValueError("sizes must be positive (half-lengths in metres)")
        e = self.exponents[m]
        if bool(((e < EXPONENT_MIN) | (e > EXPONENT_MAX)).any()):
            raise ValueError(f"exponents must lie in [{EXPONENT_MIN}, {EXPONENT_MAX}]")
        if bool((self.quaternions[m].norm(dim=-1) < 1e-6).any()):
            raise ValueError("quaternions must be non-zero (x, y, z, w)")

    @property
    def num_scenes(self) -> int:
        return int(self.sizes.shape[0])

    @property
    def max_objects(self) -> int:
        return int(self.sizes.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        return self.sizes.dtype

    def to(self, dtype: torch.dtype) -> SceneBatch:
        """The same scenes with float tensors of ``dtype``."""
        return SceneBatch(
            self.sizes.to(dtype),
            self.exponents.to(dtype),
            self.positions.to(dtype),
            self.quaternions.to(dtype),
            self.mask,
        )

    @staticmethod
    def cat(parts: list[SceneBatch]) -> SceneBatch:
        """The scenes of ``parts`` (same slot count N) in one batch, in order."""
        return SceneBatch(
            torch.cat([p.sizes for p in parts]),
            torch.cat([p.exponents for p in parts]),
            torch.cat([p.positions for p in parts]),
            torch.cat([p.quaternions for p in parts]),
            torch.cat([p.mask for p in parts]),
        )

    def with_poses(self, positions: Tensor, quaternions: Tensor) -> SceneBatch:
        """The same objects at other poses (shapes as the attributes)."""
        return SceneBatch(self.sizes, self.exponents, positions, quaternions, self.mask)

    def select(self, index: Tensor | slice) -> SceneBatch:
        """A sub-batch of scenes (``index`` selects along B)."""
        return SceneBatch(
            self.sizes[index],
            self.exponents[index],
            self.positions[index],
            self.quaternions[index],
            self.mask[index],
        )

    def permute_objects(self, permutation: Tensor) -> SceneBatch:
        """Reorder the objects of every scene by ``permutation`` ((N,) long)."""
        return SceneBatch(
            self.sizes[:, permutation],
            self.exponents[:, permutation],
            self.positions[:, permutation],
            self.quaternions[:, permutation],
            self.mask[:, permutation],
        )
