"""``sqpd data generate --ray``: a 2-node Ray cluster on loopback writes the same shards (the
same sha256) and manifest as a local run, resumes as one, and a missing Ray or cluster is a
clear error. Skipped when the 'ray' extra is not installed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.camera import CloudConfig, official_camera
from sqpd.client.sim.episode import SceneConfig
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.client.sim.ray_cluster import is_loopback, map_ordered
from sqpd.client.sim.ray_generate import chunks, generate_on_ray, run_on_ray

pytestmark = pytest.mark.slow


def _config(out: Path) -> GenerateConfig:
    """22 scenes of 1-3 objects in shards of 5 (the last ones short), a small camera."""
    scene = SceneConfig(
        n_objects=1, cloud=CloudConfig(n_points=256), cameras=(official_camera(160, 120),)
    )
    return GenerateConfig(out=out, seed=11, train=12, val=4, test=6, shard_size=5,
                          object_counts=(1, 2, 3), scene=scene, progress=False)  # fmt: skip


def _shard_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): fmt.file_sha256(p) for p in sorted(root.rglob("*.npz"))}


def _node_of_task(_: int) -> str:
    import ray

    return str(ray.get_runtime_context().get_node_id())


def test_chunks_cover_every_scene_once(tmp_path: Path) -> None:
    from sqpd.client.sim.generate import plan

    tasks = plan(_config(tmp_path))
    parts = chunks(tasks, scenes_per_task=2)
    for task in tasks:
        scenes = [i for t, first, count in parts if t is task for i in range(first, first + count)]
        assert scenes == list(range(task.first, task.first + task.count))


def test_loopback_addresses() -> None:
    for address in ("local", "127.0.0.1:6379", "localhost"):
        assert is_loopback(address), address
    for address in ("auto", "10.0.0.5:6379"):
        assert not is_loopback(address), address


def test_two_ray_nodes_write_the_shards_of_a_local_run(two_node_ray: str, tmp_path: Path) -> None:
    import ray

    alive = [n for n in ray.nodes() if n["Alive"]]  # type: ignore[no-untyped-call]
    assert len(alive) == 2
    assert all(n["NodeManagerAddress"] == "127.0.0.1" for n in alive)
    # With one CPU per node, two tasks at a time run on both nodes.
    assert len(set(map_ordered(_node_of_task, list(range(8))))) == 2

    local, on_ray = tmp_path / "local", tmp_path / "ray"
    generate(_config(local))
    manifest, cost = generate_on_ray(_config(on_ray), two_node_ray)
    hashes = _shard_hashes(local)
    assert len(hashes) == 6  # train 3 shards, val 1, test 2
    assert _shard_hashes(on_ray) == hashes
    assert (on_ray / fmt.MANIFEST).read_bytes() == (local / fmt.MANIFEST).read_bytes()
    assert sum(s["records"] for s in manifest["splits"]["train"]["shards"]) == 12
    assert cost.physics > 0  # the tasks' own cost comes back to the driver

    # Resuming: a lost shard (and a corrupted one) is made again, the others are skipped.
    (on_ray / "train" / "shard-00001.npz").unlink()
    (on_ray / "test" / "shard-00000.npz").write_bytes(b"not a shard")
    made: list[str] = []

    def counting(tasks: list) -> object:  # type: ignore[type-arg]
        made.extend(str(t.path.relative_to(on_ray)) for t in tasks)
        return run_on_ray(tasks, scenes_per_task=2)

    generate(_config(on_ray), runner=counting)  # type: ignore[arg-type]
    assert sorted(made) == ["test/shard-00000.npz", "train/shard-00001.npz"]
    assert _shard_hashes(on_ray) == hashes
    settings = json.loads((on_ray / fmt.SETTINGS).read_text())
    assert settings["seed"] == 11


def test_a_cluster_that_does_not_answer_is_one_line_of_error(tmp_path: Path) -> None:
    """In a fresh process (not connected), an address nobody listens on ends the command in
    bounded time: exit 2 and one line naming the address, no traceback, no shard."""
    pytest.importorskip("ray", reason="the 'ray' extra is not installed")
    import os
    import subprocess
    import sys

    out = tmp_path / "never"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "SQPD_RAY_CONNECT_TIMEOUT_S": "5"}
    run = subprocess.run(
        [sys.executable, "-m", "sqpd.service.cli", "data", "generate", str(out), "--train", "2",
         "--val", "0", "--test", "0", "--no-progress", "--ray", "127.0.0.1:9"],
        capture_output=True, text=True, timeout=300, check=False, env=env,
    )  # fmt: skip
    assert run.returncode == 2, run.stdout + run.stderr[-2000:]
    assert "error: --ray 127.0.0.1:9: no Ray cluster there" in run.stderr
    assert "Traceback" not in run.stderr
    assert not list(out.rglob("*.npz"))
