"""What the kernel tests share: their random scenes and the torch reference of the repulsion
(``repulse`` with every compiled kernel refused)."""

from __future__ import annotations

import pytest
import torch

from sqpd.models import repulsion
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes

F64 = torch.float64
KERNELS = ("repulse_upright_surface", "repulse_upright", "separate_upright")


def scenes(batch: int, objects: int, seed: int, penetrating: bool = True) -> SceneBatch:
    """``batch`` float64 scenes of exactly ``objects`` objects (penetrating 2–12 mm as placed)."""
    spec = SceneSpec(
        min_objects=objects,
        max_objects=objects,
        penetration=(0.002, 0.012) if penetrating else None,
    )
    return random_scenes(batch, spec, seed, dtype=F64)


def torch_path(scene: SceneBatch, config: RepulsionConfig, monkeypatch: pytest.MonkeyPatch
               ) -> RepulsionResult:  # fmt: skip
    """``repulse(scene, config)`` with every kernel refused: the torch path of both stages."""
    with monkeypatch.context() as patch:
        for name in KERNELS:
            patch.setattr(repulsion, name, lambda *args, **kwargs: None)
        return repulse(scene, config)
