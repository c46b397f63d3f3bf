"""Making a dataset: splits of scenes cut into shards, simulated by spawn-started worker processes.

Scene i of a split has ``object_counts[i % len(object_counts)]`` objects (so 12000 scenes over
1..4 objects give 3000 of each) and its own Generator from (seed, split, i): the arrays do not
depend on the number of workers or on resuming. A shard whose file and sidecar exist and whose
hash matches is skipped, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tqdm import tqdm

from sqpd import __version__
from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.episode import (
    DEFAULT_SLOTS,
    ENGINES,
    MAX_OBJECTS,
    CostSplit,
    Engine,
    Record,
    SceneConfig,
    simulate_scene,
)
from sqpd.client.sim.objects import SizeSet


@dataclass(frozen=True)
class SplitSpec:
    """One split: ``scenes`` scenes of ``pushes`` pushes each, sizes from ``size_set``."""

    name: str
    code: int
    scenes: int
    pushes: int
    size_set: SizeSet


@dataclass(frozen=True)
class GenerateConfig:
    """What ``sqpd data generate`` makes. ``scene`` is the template; its n_objects, size_set and
    pushes are set per scene from ``object_counts`` and the split.

    ``sizes="thesis"`` draws train sizes from the official "known" lists and the other splits'
    from the "unknown" lists; ``"fresh"`` draws every split's sizes continuously over the lists'
    ranges (so no test size was trained on). ``train_pushes`` consecutive pushes are made on
    each training scene (1 = the thesis's single-push data). ``engine`` simulates the scenes
    (``"pybullet"``: the second-engine split, same rules and format).
    """

    out: Path
    seed: int = 0
    train: int = 12000
    val: int = 1200
    test: int = 1200
    sequences: int = 0
    sequence_length: int = 5
    object_counts: tuple[int, ...] = (1, 2, 3, 4)
    shard_size: int = 100
    workers: int = 1
    progress: bool = True
    scene: SceneConfig = field(default_factory=lambda: SceneConfig(n_objects=1))
    sizes: Literal["thesis", "fresh"] = "thesis"
    train_pushes: int = 1
    engine: Engine = "mujoco"

    def __post_init__(self) -> None:
        if not self.object_counts:
            raise ValueError("object counts must not be empty")
        bad = [n for n in self.object_counts if not 1 <= n <= MAX_OBJECTS]
        if bad:
            raise ValueError(f"object counts must be in 1..{MAX_OBJECTS}, got {bad}")
        for name in ("train", "val", "test", "sequences"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name} must be >= 0, got {getattr(self, name)}")
        if self.sizes not in ("thesis", "fresh"):
            raise ValueError(f"sizes must be 'thesis' or 'fresh', got {self.sizes!r}")
        if self.train_pushes < 1:
            raise ValueError(f"--train-pushes must be >= 1, got {self.train_pushes}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.sequence_length < 1:
            raise ValueError(f"sequence length must be >= 1, got {self.sequence_length}")
        if self.shard_size < 1:
            raise ValueError(f"shard size must be >= 1, got {self.shard_size}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    def splits(self) -> list[SplitSpec]:
        """The non-empty splits, with the size sets that ``sizes`` gives them."""
        train_set: SizeSet = "known" if self.sizes == "thesis" else "fresh"
        other_set: SizeSet = "unknown" if self.sizes == "thesis" else "fresh"
        all_splits = [
            SplitSpec("train", 0, self.train, self.train_pushes, train_set),
            SplitSpec("val", 1, self.val, 1, other_set),
            SplitSpec("test", 2, self.test, 1, other_set),
            SplitSpec("sequences", 3, self.sequences, self.sequence_length, other_set),
        ]
        return [s for s in all_splits if s.scenes > 0]

    def settings(self) -> dict[str, Any]:
        """JSON-ready settings that determine the arrays (not workers, progress or the folder)."""
        d: dict[str, Any] = _jsonable(dataclasses.asdict(self))
        for k in ("out", "workers", "progress"):
            d.pop(k)
        # Datasets made before these settings existed keep their stored settings (and resume).
        for k, default in (("sizes", "thesis"), ("train_pushes", 1), ("engine", "mujoco")):
            if d[k] == default:
                d.pop(k)
        if d["scene"]["placement"]["contact_gap"] is None:  # not packed
            d["scene"]["placement"].pop("contact_gap")
        d["format"], d["version"] = fmt.FORMAT_NAME, fmt.FORMAT_VERSION
        return d


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


@dataclass(frozen=True)
class ShardTask:
    """Scenes [first, first + count) of a split, written to ``path``."""

    split: SplitSpec
    index: int
    first: int
    count: int
    path: Path
    seed: int
    object_counts: tuple[int, ...]
    scene: SceneConfig
    engine: Engine = "mujoco"


@dataclass
class ShardResult:
    task: ShardTask
    records: int
    sha256: str
    cost: CostSplit


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def shard_complete(task: ShardTask) -> bool:
    """Whether the shard exists, its sidecar describes this task and its hash matches."""
    side = _sidecar(task.path)
    if not (task.path.is_file() and side.is_file()):
        return False
    try:
        info = json.loads(side.read_text())
    except json.JSONDecodeError:
        return False
    expected = {"first_scene": task.first, "scenes": task.count}
    if any(info.get(k) != v for k, v in expected.items()):
        return False
    return bool(info.get("sha256") == fmt.file_sha256(task.path))


def simulate_scenes(task: ShardTask, first: int, count: int) -> tuple[list[Record], CostSplit]:
    """The records of scenes [first, first + count) of the task's split, in scene order, and
    what simulating them cost (a worker's or a Ray task's job; the arrays depend only on the
    dataset seed, the split and the scene index)."""
    cost = CostSplit()
    records: list[Record] = []
    for i in range(first, first + count):
        n = task.object_counts[i % len(task.object_counts)]
        cfg = dataclasses.replace(
            task.scene, n_objects=n, size_set=task.split.size_set, pushes=task.split.pushes,
            slots=max(DEFAULT_SLOTS, *task.object_counts),
        )  # fmt: skip
        records.extend(simulate_scene(cfg, task.seed, task.split.code, i, cost, task.engine))
    return records, cost


def write_shard(task: ShardTask, records: list[Record], cost: CostSplit) -> ShardResult:
    """Write the task's shard of ``records`` (all its scenes', in order) and its sidecar."""
    with cost.measure("writing"):
        sha = fmt.write_shard(task.path, fmt.stack_records(records))
        fmt.write_json(
            _sidecar(task.path),
            {
                "first_scene": task.first,
                "scenes": task.count,
                "records": len(records),
                "sha256": sha,
            },
        )
    return ShardResult(task, len(records), sha, cost)


def make_shard(task: ShardTask) -> ShardResult:
    """Simulate the task's scenes and write the shard and its sidecar (run in a worker)."""
    return write_shard(task, *simulate_scenes(task, task.first, task.count))


def plan(cfg: GenerateConfig) -> list[ShardTask]:
    """All shard tasks of the dataset, in order."""
    tasks = []
    for split in cfg.splits():
        for k, first in enumerate(range(0, split.scenes, cfg.shard_size)):
            count = min(cfg.shard_size, split.scenes - first)
            path = cfg.out / split.name / f"shard-{k:05d}.npz"
            tasks.append(
                ShardTask(
                    split, k, first, count, path, cfg.seed, cfg.object_counts, cfg.scene, cfg.engine
                )
            )
    return tasks


def check_writable(out: Path) -> None:
    """Create ``out`` if needed and check that files can be written there (ValueError if not)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise ValueError(f"cannot write to output folder {out}: {exc.strerror or exc}") from exc


#: How the shards still to make are made: the shard tasks in, the written shards out (in any
#: order). :func:`run_local` by default; :mod:`sqpd.client.sim.ray_generate` on Ray.
ShardRunner = Callable[[list[ShardTask]], Iterator[ShardResult]]


def run_local(tasks: list[ShardTask], workers: int) -> Iterator[ShardResult]:
    """Make the shards in this process, or in ``workers`` spawn-started processes."""
    if workers == 1 or len(tasks) <= 1:
        yield from map(make_shard, tasks)
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, len(tasks)), initializer=_worker_init) as pool:
        yield from pool.imap_unordered(make_shard, tasks)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def generate(
    cfg: GenerateConfig, runner: ShardRunner | None = None
) -> tuple[dict[str, Any], CostSplit]:
    """Make (or finish) the dataset in ``cfg.out``; returns the manifest and the cost split of the
    shards made in this run (skipped shards cost nothing). ``runner`` makes the missing shards
    (default: :func:`run_local` with ``cfg.workers``); the settings, the resume check and the
    manifest stay here."""
    check_writable(cfg.out)
    settings = cfg.settings()
    settings_path = cfg.out / fmt.SETTINGS
    if settings_path.is_file():
        old = json.loads(settings_path.read_text())
        if old != json.loads(json.dumps(settings)):
            raise ValueError(
                f"{cfg.out} holds a dataset made with other settings; use another folder"
            )
    else:
        fmt.write_json(settings_path, settings)
    tasks = plan(cfg)
    todo = [t for t in tasks if not shard_complete(t)]
    done_scenes = sum(t.count for t in tasks) - sum(t.count for t in todo)
    total = sum(t.count for t in tasks)
    cost = CostSplit()
    bar = tqdm(
        total=total, initial=done_scenes, unit="scene", disable=not cfg.progress, file=sys.stderr
    )
    with bar:
        make = runner or (lambda tasks: run_local(tasks, cfg.workers))
        for result in make(todo):
            cost.add(result.cost)
            bar.update(result.task.count)
    manifest = _manifest(cfg, tasks, settings)
    fmt.write_json(cfg.out / fmt.MANIFEST, manifest)
    return manifest, cost


def _manifest(
    cfg: GenerateConfig, tasks: list[ShardTask], settings: dict[str, Any]
) -> dict[str, Any]:
    splits: dict[str, Any] = {}
    for split in cfg.splits():
        shards = []
        for t in (t for t in tasks if t.split == split):
            info = json.loads(_sidecar(t.path).read_text())
            shards.append({"file": str(t.path.relative_to(cfg.out)), **info})
        splits[split.name] = {
            "scenes": split.scenes,
            "pushes_per_scene": split.pushes,
            "size_set": split.size_set,
            "records": sum(s["records"] for s in shards),
            "shards": shards,
        }
    return {
        "format": fmt.FORMAT_NAME,
        "version": fmt.FORMAT_VERSION,
        "generator": f"sqpd {__version__}",
        "seed": cfg.seed,
        "settings": settings,
        "splits": splits,
        "fields": fmt.field_table(),
        "status_codes": fmt.STATUS_NAMES,
        "kind_codes": fmt.KIND_NAMES,
        "frames": (
            "world = robot base frame, metres; quaternions scalar-last (x, y, z, w); "
            "table top z = 0.243"
        ),
    }
