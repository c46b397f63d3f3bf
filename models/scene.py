"""A batch of tabletop scenes: superquadric objects with poses, padded to a common count.

Frames and units: poses are in the world (robot base) frame, positions in metres, orientations
as quaternions scalar-last (x, y, z, w). ``mask`` marks the real objects of each scene; padded
entries may hold anything finite and are ignored.

A batch has three forms, as pytorch3d's ``Pointclouds`` has: a list of per-scene objects
(:class:`SceneObjects`, K_b objects each), the padded tensors of :class:`SceneBatch` (N slots,
the real objects first) and the packed list of all M real objects
(:meth:`SceneBatch.packed_index`). :meth:`SceneBatch.from_list` and :meth:`SceneBatch.to_list`
convert between list and padded; every packer of the project goes through them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.client.schema import EXPONENT_MAX, EXPONENT_MIN

#: What a padded slot holds: a 1 cm cube-like superquadric at the origin, unrotated. Any valid
#: shape would do; one placeholder everywhere keeps padded batches comparable.
PAD_SIZE = 0.01
PAD_EXPONENT = 1.0


class SceneObjects(NamedTuple):
    """The K objects of one scene, unpadded (the list form of a :class:`SceneBatch`).

    Attributes:
        sizes: (K, 3) half-lengths, metres. exponents: (K, 2) e1, e2.
        positions: (K, 3) centres, metres, world frame.
        quaternions: (K, 4) orientations (x, y, z, w), world frame.
    """

    sizes: Tensor
    exponents: Tensor
    positions: Tensor
    quaternions: Tensor


def _host(value: Tensor) -> NDArray[Any]:
    """``value`` as a host numpy array (detached; a float dtype numpy lacks as float64). The
    checks below test every batch made: on a few objects their handful of reductions take
    about a third of the time in numpy that they take as torch operations."""
    t = value.detach()
    if t.device.type != "cpu":
        t = t.cpu()
    if t.dtype not in (torch.bool, torch.float32, torch.float64):
        t = t.to(torch.float64)
    return t.numpy()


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
        self._check_shapes()
        self._check_superquadrics()
        self._check_poses()

    def _check_superquadrics(self) -> None:
        """The real objects' sizes are finite and positive, their exponents within bounds."""
        sizes, exponents = _host(self.sizes), _host(self.exponents)
        with np.errstate(invalid="ignore"):  # NaN compares False: refused as not finite
            good = (np.isfinite(sizes) & (sizes > 0)).all(-1)
            good &= (
                np.isfinite(exponents) & (exponents >= EXPONENT_MIN) & (exponents <= EXPONENT_MAX)
            ).all(-1)
        if not good[_host(self.mask)].all():  # one test on the way in; the field and rule after
            shapes = torch.cat((self.sizes, self.exponents), -1)[self.mask]  # (M, 5)
            e = shapes[:, 3:]
            _finite("sizes", shapes[:, :3])
            _finite("exponents", e)
            if bool((shapes[:, :3] <= 0).any()):
                raise ValueError("sizes must be positive (half-lengths in metres)")
            raise ValueError(f"exponents must lie in [{EXPONENT_MIN}, {EXPONENT_MAX}]")

    @staticmethod
    def _of_checked(
        sizes: Tensor, exponents: Tensor, positions: Tensor, quaternions: Tensor, mask: Tensor
    ) -> SceneBatch:
        """A batch of values taken from batches already checked (a selection, a concatenation,
        the same shapes at new poses): the shape checks only. The value checks (a dozen small
        tensor operations, ~0.05 ms) ran when those batches were made."""
        batch = object.__new__(SceneBatch)
        for name, value in (("sizes", sizes), ("exponents", exponents), ("positions", positions),
                            ("quaternions", quaternions), ("mask", mask)):  # fmt: skip
            object.__setattr__(batch, name, value)
        batch._check_shapes()
        return batch

    def _check_poses(self) -> None:
        """The real objects' poses are finite and their quaternions non-zero."""
        positions, q = _host(self.positions), _host(self.quaternions)
        with np.errstate(all="ignore"):  # NaN and overflow: refused, or not near zero
            good = np.isfinite(positions).all(-1) & np.isfinite(q).all(-1)
            good &= np.sqrt(np.square(q, dtype=np.float64).sum(-1)) >= 1e-6
        if not good[_host(self.mask)].all():  # the field and rule only on failure
            poses = torch.cat((self.positions, self.quaternions), -1)[self.mask]  # (M, 7)
            quaternions = poses[:, 3:]
            _finite("positions", poses[:, :3])
            _finite("quaternions", quaternions)
            raise ValueError("quaternions must be non-zero (x, y, z, w)")

    def _check_shapes(self) -> None:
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

    @staticmethod
    def from_padded(
        sizes: Tensor, exponents: Tensor, positions: Tensor, quaternions: Tensor, mask: Tensor
    ) -> SceneBatch:
        """A batch from padded tensors whose padded slots may hold anything (even NaN); those
        slots get the placeholder (:data:`PAD_SIZE`, :data:`PAD_EXPONENT`, origin, identity)."""
        m = mask[..., None]
        identity = quaternions.new_tensor([0.0, 0.0, 0.0, 1.0])
        return SceneBatch(
            torch.where(m, sizes, sizes.new_tensor(PAD_SIZE)),
            torch.where(m, exponents, exponents.new_tensor(PAD_EXPONENT)),
            torch.where(m, positions, positions.new_zeros(())),
            torch.where(m, quaternions, identity),
            mask,
        )

    @staticmethod
    def from_list(
        scenes: Sequence[SceneObjects],
        max_objects: int | None = None,
        dtype: torch.dtype | None = None,
    ) -> SceneBatch:
        """Pad per-scene objects into one batch: scene b's K_b objects fill slots 0..K_b−1.

        Args:
            scenes: B scenes (a scene may have no objects).
            max_objects: slot count N (default: the largest K_b, at least 1).
            dtype: float dtype of the batch (default: that of the first scene's sizes, or
                float32 when there is none).
        """
        counts = [int(s.sizes.shape[0]) for s in scenes]
        n = max([1, *counts]) if max_objects is None else max_objects
        if counts and max(counts) > n:
            raise ValueError(f"a scene has {max(counts)} objects, more than max_objects={n}")
        if dtype is None:
            dtype = scenes[0].sizes.dtype if scenes else torch.float32
        b = len(scenes)
        sizes = torch.full((b, n, 3), PAD_SIZE, dtype=dtype)
        exponents = torch.full((b, n, 2), PAD_EXPONENT, dtype=dtype)
        positions = torch.zeros((b, n, 3), dtype=dtype)
        quaternions = torch.zeros((b, n, 4), dtype=dtype)
        quaternions[..., 3] = 1.0
        mask = torch.zeros((b, n), dtype=torch.bool)
        for s, (objects, k) in enumerate(zip(scenes, counts, strict=True)):
            sizes[s, :k] = objects.sizes
            exponents[s, :k] = objects.exponents
            positions[s, :k] = objects.positions
            quaternions[s, :k] = objects.quaternions
            mask[s, :k] = True
        return SceneBatch(sizes, exponents, positions, quaternions, mask)

    def to_list(self) -> list[SceneObjects]:
        """The real objects of each scene (B entries of K_b objects), in slot order."""
        return [
            SceneObjects(
                self.sizes[s][m], self.exponents[s][m], self.positions[s][m], self.quaternions[s][m]
            )
            for s, m in enumerate(self.mask)
        ]

    def packed_index(self) -> tuple[Tensor, Tensor, Tensor]:
        """The packed form's bookkeeping: the M real objects of all scenes in one flat list.

        Returns:
            scene (M,) and slot (M,) long of each packed object, and (B, N) long, the packed
            index of each slot (−1 for padding).
        """
        b, n = self.mask.shape
        scene, slot = self.mask.nonzero(as_tuple=True)
        index = torch.full((b, n), -1, dtype=torch.long)
        index[scene, slot] = torch.arange(scene.shape[0])
        return scene, slot, index

    @property
    def counts(self) -> Tensor:
        """(B,) long: the number of real objects in each scene."""
        return self.mask.sum(-1)

    def pad_to(self, max_objects: int) -> SceneBatch:
        """The same scenes with ``max_objects`` ≥ N slots (the new slots are placeholders)."""
        extra = max_objects - self.max_objects
        if extra < 0:
            raise ValueError(f"cannot pad {self.max_objects} slots down to {max_objects}")
        if extra == 0:
            return self
        none = SceneObjects(*(self.sizes.new_zeros((0, k)) for k in (3, 2, 3, 4)))
        blank = SceneBatch.from_list([none] * self.num_scenes, extra, self.dtype)
        return SceneBatch._of_checked(
            torch.cat((self.sizes, blank.sizes), dim=1),
            torch.cat((self.exponents, blank.exponents), dim=1),
            torch.cat((self.positions, blank.positions), dim=1),
            torch.cat((self.quaternions, blank.quaternions), dim=1),
            torch.cat((self.mask, blank.mask), dim=1),
        )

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
    def cat(parts: Sequence[SceneBatch]) -> SceneBatch:
        """The scenes of ``parts`` in one batch, in order, padded to the largest slot count."""
        n = max(p.max_objects for p in parts)
        parts = [p.pad_to(n) for p in parts]
        return SceneBatch._of_checked(
            torch.cat([p.sizes for p in parts]),
            torch.cat([p.exponents for p in parts]),
            torch.cat([p.positions for p in parts]),
            torch.cat([p.quaternions for p in parts]),
            torch.cat([p.mask for p in parts]),
        )

    def with_poses(self, positions: Tensor, quaternions: Tensor) -> SceneBatch:
        """The same objects at other poses (shapes as the attributes); the new poses are
        checked, the shapes were."""
        batch = SceneBatch._of_checked(
            self.sizes, self.exponents, positions, quaternions, self.mask
        )
        batch._check_poses()
        return batch

    def select(self, index: Tensor | slice) -> SceneBatch:
        """A sub-batch of scenes (``index`` selects along B)."""
        return SceneBatch._of_checked(
            self.sizes[index],
            self.exponents[index],
            self.positions[index],
            self.quaternions[index],
            self.mask[index],
        )

    def permute_objects(self, permutation: Tensor) -> SceneBatch:
        """Reorder the objects of every scene by ``permutation`` ((N,) long)."""
        return SceneBatch._of_checked(
            self.sizes[:, permutation],
            self.exponents[:, permutation],
            self.positions[:, permutation],
            self.quaternions[:, permutation],
            self.mask[:, permutation],
        )
