"""Fixtures shared by all test packages: the bundled checkpoints and one tiny simulated dataset.

Tests whose assertions depend on particular simulated scenes (a seed chosen so that predictions
penetrate, or enough scenes to train on) make their own dataset with
:func:`tests.helpers.simulate_dataset` and say why.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import BUNDLED_WEIGHTS, simulate_dataset


@pytest.fixture(scope="session")
def bundled_weights() -> Path:
    """The folder of the bundled checkpoints (``models/weights``)."""
    if not (BUNDLED_WEIGHTS / "dynamics.json").exists():
        pytest.fail(f"no bundled dynamics checkpoint in {BUNDLED_WEIGHTS}")
    return BUNDLED_WEIGHTS


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny dataset made once by the real simulator (about 2 s): train 8, val 4 and test 8
    scenes of 2 or 3 objects, and 6 sequences of 3 pushes, in shards of 8."""
    return simulate_dataset(
        tmp_path_factory.mktemp("tiny_dataset"), seed=5, train=8, val=4, test=8, sequences=6,
        sequence_length=3, shard_size=8, object_counts=(2, 3),
    )  # fmt: skip
