"""Helpers shared by the test packages: the repository's folders, a simulated dataset, PNG checks
and small hand-built scenes. The fixtures built on them are in ``tests/conftest.py``."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from sqpd.models.scene import SceneBatch

#: The repository root (the folder holding ``models/``, ``client/``, ``service/``, ``tests/``).
REPO_ROOT = Path(__file__).resolve().parents[1]
#: The checkpoints bundled with the package (``sqpd/models/weights``), found by path: the tests
#: load them directly, independently of how the service finds them.
BUNDLED_WEIGHTS = REPO_ROOT / "models" / "weights"
#: The first eight bytes of every PNG file.
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def simulate_dataset(out: Path, **config: Any) -> Path:
    """A dataset made by the real simulator (``sqpd data generate``) in ``out``; ``config`` are
    :class:`~sqpd.client.sim.generate.GenerateConfig` fields (no progress bar)."""
    from sqpd.client.sim.generate import GenerateConfig, generate

    generate(GenerateConfig(out=out, progress=False, **config))
    return out


def assert_png(
    path: Path, size: tuple[int, int] | None = None, *, coloured: int | None = None
) -> NDArray[Any]:
    """Check that ``path`` is a PNG (signature and IHDR header) and return its decoded pixels.

    Args:
        size: the expected (width, height) in pixels, checked in the header and decoded.
        coloured: when given, the picture must show something: not (almost) uniform, not
            (almost) blank (white), and more than ``coloured`` strongly coloured pixels.
    """
    from matplotlib import image

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR", f"{path}: no IHDR header chunk"
    width, height = struct.unpack(">II", data[16:24])
    if size is not None:
        assert (width, height) == size, f"{path}: {width}×{height} pixels, not {size}"
    pixels = np.asarray(image.imread(path))
    assert pixels.shape[:2] == (height, width), f"{path}: decoded as {pixels.shape}"
    if coloured is not None:
        rgb = pixels[..., :3]
        assert float(rgb.var()) > 1e-3, f"{path}: the picture is (almost) uniform"
        assert (rgb.min(axis=-1) < 0.9).mean() > 0.02, f"{path}: the picture is (almost) blank"
        saturated = rgb.max(axis=-1) - rgb.min(axis=-1) > 0.3
        assert saturated.sum() > coloured, f"{path}: no coloured objects"
    return pixels


def boxes(half: list[list[float]], xy: list[list[float]], yaw: list[float]) -> SceneBatch:
    """One scene of upright boxes (half extents in m) resting on a table at z = 0, float64."""
    import torch

    from sqpd.models.scene import SceneBatch

    a = torch.tensor(half, dtype=torch.float64)
    p = torch.zeros((len(half), 3), dtype=torch.float64)
    p[:, :2] = torch.tensor(xy, dtype=torch.float64)
    p[:, 2] = a[:, 2]
    theta = torch.tensor(yaw, dtype=torch.float64)
    q = torch.zeros((len(half), 4), dtype=torch.float64)
    q[:, 2], q[:, 3] = torch.sin(theta / 2), torch.cos(theta / 2)
    e = torch.full((len(half), 2), 0.2, dtype=torch.float64)
    mask = torch.ones((1, len(half)), dtype=torch.bool)
    return SceneBatch(a[None], e[None], p[None], q[None], mask)
