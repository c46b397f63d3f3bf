"""Fixtures shared by all test packages: the bundled checkpoints and one tiny simulated dataset.

Tests whose assertions depend on particular simulated scenes (a seed chosen so that predictions
penetrate, or enough scenes to train on) make their own dataset with
:func:`tests.helpers.simulate_dataset` and say why.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

from tests.helpers import BUNDLED_WEIGHTS, simulate_dataset

# Property tests draw the same examples on every run (CI included), so that a red run names a
# change, not a new draw; HYPOTHESIS_PROFILE=explore draws afresh to look for new cases.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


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


@pytest.fixture(scope="session")
def two_node_ray() -> Iterator[str]:
    """A 2-node Ray cluster on loopback (``ray.cluster_utils.Cluster``, one CPU per node, no
    dashboard; about 8 s), this process connected to it; its address. Skipped without Ray."""
    pytest.importorskip("ray", reason="the 'ray' extra is not installed")
    import ray
    from ray.cluster_utils import Cluster

    from sqpd.client.sim.ray_cluster import use_loopback

    use_loopback()
    node: dict[str, Any] = {
        "num_cpus": 1, "include_dashboard": False, "node_ip_address": "127.0.0.1"
    }  # fmt: skip
    cluster = Cluster(initialize_head=True, head_node_args=node)
    try:
        cluster.add_node(wait=True, **node)
        cluster.wait_for_nodes(timeout=60)
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
        yield str(cluster.address)
    finally:
        ray.shutdown()
        cluster.shutdown()  # type: ignore[no-untyped-call]
