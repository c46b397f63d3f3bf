"""The torch reference of the repulsion: ``repulse`` with every compiled kernel refused, for
the tests that compare the kernels against it."""

from __future__ import annotations

import pytest

from sqpd.models import repulsion
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch

KERNELS = ("repulse_upright_surface", "repulse_upright", "separate_upright")


def torch_path(scene: SceneBatch, config: RepulsionConfig, monkeypatch: pytest.MonkeyPatch
               ) -> RepulsionResult:  # fmt: skip
    """``repulse(scene, config)`` with every kernel refused: the torch path of both stages."""
    with monkeypatch.context() as patch:
        for name in KERNELS:
            patch.setattr(repulsion, name, lambda *args, **kwargs: None)
        return repulse(scene, config)
