"""Benchmark of the bundled networks, the GT and R paths, the segmenters and the trainers.

Run: ``python bench/models.py [--quick] [--threads 1 2]``. Prints Markdown tables:

(a) inference latency, one scene per call, on each thread count (``torch.set_num_threads``):
    the segmentation network on (1, P, 3) (P = 2048), the recognition network on k objects ×
    512 points, the dynamics model (encoding + network + decoding) on k = 1–4 objects, the GT
    path (:meth:`GTPipeline.predict` with repulsion and its two penetration measures) and the
    R path (:meth:`RPipeline.predict` on a P-point cloud; also with the ``contact`` segmenter,
    and with it and a prior, the true objects standing in for the last push's prediction:
    :meth:`RPipeline.recognize_with_prior`); p50/p90 over scenes, with the ratio
    to the GT path of the same k and threads (the baseline, run in the same process) and the
    speed-up over one thread;
(b) segmenters: each entry of :func:`segmenters` on (1, P, 3) clouds: latency, ratio to
    "learned (arg-max)", and the matched mean IoU of its labels against the true ones;
(c) training throughput: a few optimizer steps of each trainer's loss on one batch of the
    trainer's default size (egos, clouds or objects per second).

Models: the bundled checkpoints (``models/weights``: dynamics, segmentation, recognition,
repulsion β), loaded as the service loads them (:func:`sqpd.service.loading.find_models`).
Scenes: the test split's clean records with exactly k objects (their ground-truth objects,
camera clouds ``cloud_before`` and pushes) when ``--data`` holds a dataset (read only), else
synthetic scenes from :func:`sqpd.models.scene_builder.random_scenes` (separated objects)
with clouds sampled uniformly on the objects' whole surfaces. Times are wall-clock
(``time.perf_counter``) after one warm-up call; each scene is timed ``repeats`` times and the
median kept. The full run takes about 4 minutes on 2 quiet cores, ``--quick`` about 1 minute
(2.5 minutes while other jobs share the cores).
"""

from __future__ import annotations

import argparse
import copy
import datetime
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import MISSING, dataclass, fields
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import torch
from torch import Tensor, nn

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.repulsion import OtherLoad, machine, ms, quantile, table
from sqpd.client.schema import DEFAULT_SEGMENTER, SEGMENTERS
from sqpd.client.sim.dataset_format import MANIFEST, TABLE_Z
from sqpd.models.data import SCENE_FIELDS, load_split_arrays, scenes_from_arrays
from sqpd.models.geometry import sample_surface
from sqpd.models.nets.dynamics import DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import encode_push, motion_targets
from sqpd.models.nets.recognition import RecognitionNetwork, recognition_loss
from sqpd.models.nets.segmentation import (
    SegmentationNetwork,
    hungarian_segmentation_loss,
)
from sqpd.models.pipeline import GTPipeline, RPipeline
from sqpd.models.poses import quaternion_to_matrix
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.segmenters import make_segmenter, matched_iou
from sqpd.models.threads import set_torch_threads
from sqpd.models.training.dynamics import DynamicsTrainConfig, training_loss
from sqpd.models.training.recognition import RecognitionTrainConfig
from sqpd.models.training.segmentation import SegmentationTrainConfig
from sqpd.service.loading import find_models

OBJECT_COUNTS = (1, 2, 3, 4)
#: Points per object fed to the recognition network (RPipeline's default).
RECOGNITION_POINTS = 512
#: True-surface samples per object, the recognition loss's target (synthetic training batch).
SURFACE_SAMPLES = 256
#: Clouds of each object count that the training batches cycle through.
TRAIN_POOL = 8

#: (B, P, 3) clouds (metres, table removed) and a (B, P) bool mask of the real points →
#: (B, P) long labels, 0 … S−1 for the objects found, −1 for points left out.
Segmenter = Callable[[Tensor, Tensor], Tensor]
#: The segmenter the others are compared with: the network's arg-max slot (RPipeline's).
LEARNED = "learned"


@dataclass(frozen=True)
class Sizes:
    """How much to run. scenes: scenes per latency row (per object count); repeats: timed
    runs per scene (the median is kept); points: P, points per scene cloud; train_steps: timed
    optimizer steps per trainer (after one untimed); train_batch: batch size of every trainer
    (None: each trainer's default)."""

    scenes: int
    repeats: int
    points: int
    train_steps: int
    train_batch: int | None


FULL = Sizes(scenes=10, repeats=3, points=2048, train_steps=5, train_batch=None)
QUICK = Sizes(scenes=3, repeats=1, points=2048, train_steps=2, train_batch=None)


# ---------------------------------------------------------------------------------------------
# Workloads


@dataclass(frozen=True)
class Workload:
    """R scenes of exactly k objects.

    Attributes:
        scenes: (R, k) ground-truth objects, float64, world frame, metres, quaternions x,y,z,w.
        clouds: (R, P, 3) float32 scene clouds, world frame, metres, table removed.
        labels: (R, P) long, the object (0 … k−1) each point lies on.
        push_start: (R, 3) pusher start, metres. push_direction: (R, 3) unit direction.
    """

    scenes: SceneBatch
    clouds: Tensor
    labels: Tensor
    push_start: Tensor
    push_direction: Tensor

    @property
    def objects(self) -> int:
        return self.scenes.max_objects

    def scene(self, r: int) -> SceneBatch:
        """Scene r as a B = 1 batch."""
        return self.scenes.select(slice(r, r + 1))


def first_slots(scenes: SceneBatch, k: int) -> SceneBatch:
    """The first k object slots of every scene."""
    return SceneBatch(
        scenes.sizes[:, :k],
        scenes.exponents[:, :k],
        scenes.positions[:, :k],
        scenes.quaternions[:, :k],
        scenes.mask[:, :k],
    )


def has_dataset(data: Path) -> bool:
    return (data / MANIFEST).exists() and (data / "test").is_dir()


def real_workloads(data: Path, count: int, points: int) -> dict[int, Workload]:
    """The first ``count`` clean test records with k objects, for each k (``points`` of each
    cloud, a seeded random subset of the stored 2048)."""
    arrays = load_split_arrays(data, "test", (*SCENE_FIELDS, "cloud_before", "labels_before"))
    scenes = scenes_from_arrays(arrays, "before")
    generator = torch.Generator().manual_seed(0)
    subset = torch.randperm(arrays["cloud_before"].shape[1], generator=generator)
    subset = subset[:points].sort().values
    out = {}
    for k in OBJECT_COUNTS:
        rows = torch.nonzero(arrays["n_objects"] == k).flatten()[:count]
        out[k] = Workload(
            first_slots(scenes.select(rows), k),
            arrays["cloud_before"][rows][:, subset].float(),
            arrays["labels_before"][rows][:, subset].long() - 1,
            arrays["push_start"][rows].double(),
            arrays["push_direction"][rows].double(),
        )
    return out


def world_surface(
    scenes: SceneBatch, r: int, i: int, count: int, generator: torch.Generator
) -> Tensor:
    """(count, 3) points sampled uniformly on object i of scene r, world frame, metres."""
    local = sample_surface(scenes.sizes[r, i], scenes.exponents[r, i], count, generator)
    rotation = quaternion_to_matrix(scenes.quaternions[r, i])
    world: Tensor = local @ rotation.T + scenes.positions[r, i]
    return world


def synthetic_workload(k: int, count: int, points: int, seed: int) -> Workload:
    """``count`` random scenes of k separated objects on the table at ``TABLE_Z``; each cloud
    has ``points`` points spread evenly over the objects' surfaces (shuffled); pushes from
    :func:`synthetic_push`."""
    spec = SceneSpec(min_objects=k, max_objects=k, penetration=None, table_z=TABLE_Z)
    scenes = random_scenes(count, spec, seed, dtype=torch.float64)
    generator = torch.Generator().manual_seed(seed)
    share = [len(range(i, points, k)) for i in range(k)]
    clouds, labels = [], []
    for r in range(count):
        parts = [world_surface(scenes, r, i, share[i], generator) for i in range(k)]
        order = torch.randperm(points, generator=generator)
        clouds.append(torch.cat(parts)[order].float())
        labels.append(torch.repeat_interleave(torch.arange(k), torch.tensor(share))[order])
    return Workload(scenes, torch.stack(clouds), torch.stack(labels), *synthetic_push(scenes))


def synthetic_push(scenes: SceneBatch) -> tuple[Tensor, Tensor]:
    """(B, 3) push starts, metres, 15 cm before each scene's centre along −x and 2 cm above the
    table, and (B, 3) directions +x."""
    mask = scenes.mask[..., None].double()
    centre = (scenes.positions[:, :, :2] * mask).sum(1) / mask.sum(1).clamp_min(1.0)
    start = centre - torch.tensor([0.15, 0.0], dtype=torch.float64)
    height = torch.full((scenes.num_scenes, 1), TABLE_Z + 0.02, dtype=torch.float64)
    direction = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    return torch.cat((start, height), dim=1), direction.expand(scenes.num_scenes, 3)


def workloads(data: Path | None, sizes: Sizes) -> tuple[dict[int, Workload], str]:
    """The workload of every object count and a line saying where it comes from."""
    if data is not None and has_dataset(data):
        found = real_workloads(data, sizes.scenes, sizes.points)
        if all(len(w.clouds) > 0 for w in found.values()):
            return found, f"{data} test split (read only), first clean records with k objects"
    made = {k: synthetic_workload(k, sizes.scenes, sizes.points, 3000 + k) for k in OBJECT_COUNTS}
    return made, "synthetic: random_scenes(separated, seed 3000 + k), clouds on whole surfaces"


def object_clouds(work: Workload, r: int, generator: torch.Generator) -> Tensor:
    """(k, 512, 3) the true points of each object of scene r, resampled as RPipeline does
    (a random order, repeated cyclically when the object has fewer points)."""
    out = []
    for i in range(work.objects):
        points = work.clouds[r][work.labels[r] == i]
        if len(points) == 0:  # an object the camera does not see: its centre
            points = work.scenes.positions[r, i, None].float()
        order = torch.randperm(len(points), generator=generator)
        out.append(points[order[torch.arange(RECOGNITION_POINTS) % len(points)]])
    return torch.stack(out)


# ---------------------------------------------------------------------------------------------
# Models


@dataclass(frozen=True)
class Models:
    """The loaded checkpoints and the two paths built on them."""

    dynamics: DynamicsModel
    segmentation: SegmentationNetwork
    recognition: RecognitionNetwork
    repulsion: RepulsionConfig
    gt: GTPipeline
    r: RPipeline
    r_contact: RPipeline


def load_models(folder: Path | None) -> Models:
    """The checkpoints of ``folder`` (None: the bundled ones), as the service loads them."""
    found = find_models(folder, RepulsionConfig())
    dynamics, seg, rec = found.dynamics, found.segmentation, found.recognition
    if dynamics is None or seg is None or rec is None:
        raise SystemExit(f"models missing: {found.missing}")
    gt = GTPipeline(dynamics, found.repulsion)
    r_path = RPipeline(make_segmenter(DEFAULT_SEGMENTER, seg), rec, gt)
    r_contact = RPipeline(make_segmenter("contact", seg), rec, gt)
    return Models(dynamics, seg, rec, found.repulsion, gt, r_path, r_contact)


def segmenters(models: Models) -> dict[str, Segmenter]:
    """Name → segmenter, every one of :data:`sqpd.models.segmenters.SEGMENTERS`."""
    return {name: make_segmenter(name, models.segmentation) for name in SEGMENTERS}


# ---------------------------------------------------------------------------------------------
# Timing


@dataclass
class Timed:
    """Per-scene seconds (the median of the repeats), the other processes' load (cores) while
    they ran, and each call's return value (of its last repeat)."""

    seconds: list[float]
    load: float
    results: list[Any]

    @property
    def p50(self) -> float:
        return quantile(self.seconds, 0.5)

    @property
    def p90(self) -> float:
        return quantile(self.seconds, 0.9)


def time_calls(calls: Sequence[Callable[[], Any]], repeats: int) -> Timed:
    """Run ``calls[0]`` once untimed (warm-up), then each call ``repeats`` times."""
    calls[0]()
    meter = OtherLoad()
    seconds, results = [], []
    for call in calls:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = call()
            times.append(time.perf_counter() - start)
        seconds.append(statistics.median(times))
        results.append(result)
    return Timed(seconds, meter.cores(), results)


def inference(network: nn.Module, *inputs: Tensor) -> Any:
    """``network(*inputs)`` without gradients."""
    with torch.no_grad():
        return network(*inputs)


def r_path(models: Models, work: Workload, r: int) -> int:
    """One R-path prediction of scene r; returns the objects recognised (0 when none was and
    RPipeline refused the scene after segmenting and recognising it)."""
    start, direction = work.push_start[r : r + 1], work.push_direction[r : r + 1]
    try:
        step = models.r.predict(work.clouds[r : r + 1], start, direction, TABLE_Z)
    except ValueError:
        return 0
    return int(step.before.mask.sum())


def r_path_contact(models: Models, work: Workload, r: int, with_prior: bool) -> int:
    """One R-path prediction of scene r with the contact segmenter, with a prior (the true
    objects, standing in for the last push's prediction) or without; returns the objects
    recognised."""
    start, direction = work.push_start[r : r + 1], work.push_direction[r : r + 1]
    cloud, pipeline = work.clouds[r : r + 1], models.r_contact
    if with_prior:
        scene, _ = pipeline.recognize_with_prior(cloud, TABLE_Z, work.scene(r))
    else:
        scene = pipeline.recognize(cloud, TABLE_Z)
    if not bool(scene.mask.any()):
        return 0
    models.gt.predict(scene, start, direction, TABLE_Z)
    return int(scene.mask.sum())


def gt_path(models: Models, work: Workload, r: int) -> Any:
    """One GT-path prediction of scene r (with repulsion)."""
    start, direction = work.push_start[r : r + 1], work.push_direction[r : r + 1]
    return models.gt.predict(work.scene(r), start, direction, TABLE_Z)


def dynamics(models: Models, work: Workload, r: int) -> Any:
    """The dynamics model alone (encoding, network, decoding) on scene r."""
    start, direction = work.push_start[r : r + 1], work.push_direction[r : r + 1]
    table_z = torch.full((1,), TABLE_Z, dtype=torch.float64)
    return models.dynamics.predict(work.scene(r), start, direction, table_z)


#: Row order of table (a); the segmentation network's row has no object count.
SEGMENTATION_ROW = "segmentation net"
GT_ROW = "GT path (+ repulsion, 2 measures)"
#: The R path's segmenter (the service's default, ``Settings.segmenter``).
R_ROW = f"R path ({DEFAULT_SEGMENTER} segmenter)"
#: The candidate default segmenter for touching objects, and the prior of a closed loop.
CONTACT_ROW = "R path (contact segmenter)"
PRIOR_ROW = "R path (contact + prior)"
R_ROWS = (R_ROW, CONTACT_ROW, PRIOR_ROW)
PATH_ROWS = ("recognition net", "dynamics model (encode + net)", GT_ROW, *R_ROWS)


def path_calls(models: Models, work: Workload) -> dict[str, tuple[str, list[Callable[[], Any]]]]:
    """Row name → (input, one call per scene) for the rows of k objects."""
    generator = torch.Generator().manual_seed(0)
    k, count, points = work.objects, len(work.clouds), work.clouds.shape[1]
    objects = [object_clouds(work, r, generator) for r in range(count)]
    scenes = range(count)
    return {
        PATH_ROWS[0]: (
            f"({k}, {RECOGNITION_POINTS}, 3)",
            [partial(inference, models.recognition, objects[r]) for r in scenes],
        ),
        PATH_ROWS[1]: ("1 scene", [partial(dynamics, models, work, r) for r in scenes]),
        GT_ROW: ("1 scene", [partial(gt_path, models, work, r) for r in scenes]),
        R_ROW: (f"(1, {points}, 3)", [partial(r_path, models, work, r) for r in scenes]),
        CONTACT_ROW: (
            f"(1, {points}, 3)",
            [partial(r_path_contact, models, work, r, False) for r in scenes],
        ),
        PRIOR_ROW: (
            f"(1, {points}, 3) + prior",
            [partial(r_path_contact, models, work, r, True) for r in scenes],
        ),
    }


def cloud_pool(works: dict[int, Workload], count: int) -> list[tuple[Tensor, Tensor, int]]:
    """``count`` (cloud (1, P, 3), labels (1, P), k) taken in turn from each object count."""
    pool = [
        (w.clouds[r : r + 1], w.labels[r : r + 1], k)
        for r in range(count)
        for k, w in works.items()
        if r < len(w.clouds)
    ]
    return pool[:count]


# ---------------------------------------------------------------------------------------------
# (a) latency


Key = tuple[str, str, int]  # (row, objects, threads)


def latency_section(
    models: Models, works: dict[int, Workload], threads: Sequence[int], sizes: Sizes
) -> str:
    """Table (a)."""
    done: dict[Key, tuple[str, Timed]] = {}
    pool = cloud_pool(works, sizes.scenes)
    for t in threads:
        set_torch_threads(t)
        segment = [partial(inference, models.segmentation, cloud) for cloud, _, _ in pool]
        shape = f"(1, {sizes.points}, 3)"
        done[(SEGMENTATION_ROW, "1–4", t)] = (shape, time_calls(segment, sizes.repeats))
        for k, work in works.items():
            for name, (shape, calls) in path_calls(models, work).items():
                done[(name, str(k), t)] = (shape, time_calls(calls, sizes.repeats))
        print(f"  done: latency, {t} thread(s)", flush=True)
    rows = [latency_row(key, done) for key in done]
    order = (SEGMENTATION_ROW, *PATH_ROWS)
    rows.sort(key=lambda row: (order.index(row[0]), row[2], int(row[3])))
    header = ["network / path", "input", "objects", "threads", "p50 ms", "p90 ms",
              "p50 / GT path p50", "1-thread p50 / p50", "other load (cores)", "notes"]  # fmt: skip
    return table(header, rows)


def latency_row(key: Key, done: dict[Key, tuple[str, Timed]]) -> list[str]:
    """One row of table (a), with its ratios to the GT path and to one thread."""
    name, objects, threads = key
    shape, timed = done[key]
    gt = done.get((GT_ROW, objects, threads))
    single = done.get((name, objects, 1))
    notes = ""
    if name in R_ROWS:
        found = timed.results
        notes = f"{statistics.mean(found):.1f} objects recognised (true {objects})"
        notes += f"; {found.count(0)} scene(s) refused" if 0 in found else ""
    return [
        name,
        shape,
        objects,
        str(threads),
        ms(timed.p50),
        ms(timed.p90),
        f"{timed.p50 / gt[1].p50:.2f}" if gt else "-",
        f"{single[1].p50 / timed.p50:.2f}" if single else "-",
        f"{timed.load:.2f}",
        notes,
    ]


# ---------------------------------------------------------------------------------------------
# (b) segmenters


def segmenter_section(
    models: Models, works: dict[int, Workload], threads: Sequence[int], sizes: Sizes
) -> str:
    """Table (b)."""
    pool = cloud_pool(works, sizes.scenes)
    rows = []
    for t in threads:
        set_torch_threads(t)
        baseline = float("nan")
        for name, segment in segmenters(models).items():
            calls = [
                partial(segment, cloud, torch.ones(cloud.shape[:2], dtype=torch.bool))
                for cloud, _, _ in pool
            ]
            timed = time_calls(calls, sizes.repeats)
            baseline = timed.p50 if name == LEARNED else baseline
            iou = [
                float(matched_iou(out, truth, torch.tensor([k]))[0])
                for out, (_, truth, k) in zip(timed.results, pool, strict=True)
            ]
            rows.append([name, str(t), f"(1, {sizes.points}, 3)", ms(timed.p50), ms(timed.p90),
                         f"{timed.p50 / baseline:.2f}", f"{statistics.mean(iou):.3f}",
                         f"{timed.load:.2f}"])  # fmt: skip
        print(f"  done: segmenters, {t} thread(s)", flush=True)
    header = ["segmenter", "threads", "input", "p50 ms", "p90 ms", f"p50 / {LEARNED} p50",
              "matched mean IoU", "other load (cores)"]  # fmt: skip
    return table(header, rows)


# ---------------------------------------------------------------------------------------------
# (c) training throughput


def defaults(cls: type) -> dict[str, Any]:
    """The default values of a dataclass's fields (those that have one)."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


@dataclass(frozen=True)
class Trainer:
    """One trainer's benchmark: its loss on a fixed batch and its optimizer."""

    name: str
    loss: str
    unit: str
    batch: int
    network: nn.Module
    optimizer: torch.optim.Optimizer
    compute_loss: Callable[[], Tensor]
    grad_clip: float | None

    def step(self) -> None:
        """One optimizer step, as the trainer takes it."""
        loss = self.compute_loss()
        self.optimizer.zero_grad(set_to_none=True)
        torch.autograd.backward(loss)
        if self.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.network.parameters(), self.grad_clip)
        self.optimizer.step()


def dynamics_trainer(models: Models, batch: int | None) -> Trainer:
    """``sqpd train dynamics``'s step: AdamW on ``training_loss`` over a batch of egos from
    random scenes of 1–4 objects (zero-motion targets: the cost does not depend on them)."""
    settings = defaults(DynamicsTrainConfig)
    size = batch or int(settings["batch_size"])
    scenes = random_scenes(
        size, SceneSpec(min_objects=1, max_objects=4), seed=5, dtype=torch.float64
    )
    table_z = torch.full((size,), TABLE_Z, dtype=torch.float64)
    inputs = encode_push(scenes, *synthetic_push(scenes), table_z)
    targets = motion_targets(inputs, scenes.positions, scenes.quaternions)
    keep = torch.nonzero(inputs.ego_mask).flatten()[:size]
    x, a, y = inputs.x[keep].float(), inputs.a[keep].float(), targets[keep].float()
    network: DynamicsNetwork = copy.deepcopy(models.dynamics.network).train()
    # DynamicsTrainConfig insists on a dataset folder; training_loss reads only its loss fields.
    config = cast(DynamicsTrainConfig, SimpleNamespace(**settings))
    optimizer = torch.optim.AdamW(
        network.parameters(), lr=settings["lr"], weight_decay=settings["weight_decay"]
    )
    return Trainer("dynamics", "training_loss (cosine)", "egos", len(keep), network, optimizer,
                   lambda: training_loss(network(x, a), y, config), None)  # fmt: skip


def segmentation_trainer(models: Models, works: dict[int, Workload], batch: int | None) -> Trainer:
    """``sqpd train segmentation``'s step: Adam on the Hungarian loss over a batch of clouds
    (``points`` of each, the trainer's default or fewer), gradient clipped."""
    settings = defaults(SegmentationTrainConfig)
    size = batch or int(settings["batch_size"])
    pool = cloud_pool(works, TRAIN_POOL * len(works))
    picks = [pool[j % len(pool)] for j in range(size)]
    total = picks[0][0].shape[1]
    generator = torch.Generator().manual_seed(0)
    subset = torch.randperm(total, generator=generator)[: min(settings["points"], total)]
    clouds = torch.cat([cloud[:, subset] for cloud, _, _ in picks])
    labels = torch.cat([truth[:, subset] for _, truth, _ in picks])
    counts = torch.tensor([k for _, _, k in picks])
    network = copy.deepcopy(models.segmentation).train()
    optimizer = torch.optim.Adam(network.parameters(), lr=settings["lr"])
    return Trainer("segmentation", "hungarian_segmentation_loss", "clouds", size, network,
                   optimizer, lambda: hungarian_segmentation_loss(network(clouds), labels, counts),
                   settings["grad_clip"])  # fmt: skip


def recognition_trainer(models: Models, works: dict[int, Workload], batch: int | None) -> Trainer:
    """``sqpd train recognition``'s step: Adam on the recognition loss (normalised units) over a
    batch of object clouds (512 points) against true-surface samples, gradient clipped."""
    settings = defaults(RecognitionTrainConfig)
    size = batch or int(settings["batch_size"])
    generator = torch.Generator().manual_seed(1)
    objects = [
        (w, r, i) for w in works.values() for r in range(len(w.clouds)) for i in range(w.objects)
    ]
    picks = [objects[j % len(objects)] for j in range(size)]
    clouds = torch.stack([object_clouds(w, r, generator)[i] for w, r, i in picks])
    surface = torch.stack(
        [world_surface(w.scenes, r, i, SURFACE_SAMPLES, generator) for w, r, i in picks]
    ).float()
    network = copy.deepcopy(models.recognition).train()
    optimizer = torch.optim.Adam(network.parameters(), lr=settings["lr"])

    def loss() -> Tensor:
        out = network(clouds)
        return recognition_loss(out.size, out.exponents, out.position, out.quaternion, surface,
                                length_unit=out.scale)  # fmt: skip

    return Trainer("recognition", "recognition_loss (normalised)", "objects", size, network,
                   optimizer, loss, settings["grad_clip"])  # fmt: skip


def training_section(
    models: Models, works: dict[int, Workload], threads: Sequence[int], sizes: Sizes
) -> str:
    """Table (c)."""
    rows = []
    for t in threads:
        set_torch_threads(t)
        for trainer in (
            dynamics_trainer(models, sizes.train_batch),
            segmentation_trainer(models, works, sizes.train_batch),
            recognition_trainer(models, works, sizes.train_batch),
        ):
            timed = time_calls([trainer.step] * sizes.train_steps, 1)
            rows.append([trainer.name, trainer.loss, f"{trainer.batch} {trainer.unit}", str(t),
                         str(sizes.train_steps), ms(timed.p50),
                         f"{trainer.batch / timed.p50:.1f}", f"{timed.load:.2f}"])  # fmt: skip
        print(f"  done: training, {t} thread(s)", flush=True)
    header = ["trainer", "loss", "batch", "threads", "timed steps", "step p50 ms", "samples/s",
              "other load (cores)"]  # fmt: skip
    return table(header, rows)


# ---------------------------------------------------------------------------------------------
# main


def parse(argv: Sequence[str] | None) -> tuple[argparse.Namespace, Sizes]:
    """The command line and the sizes it asks for."""
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 scenes per row, 2 steps (~1 min)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch threads")
    parser.add_argument(
        "--data",
        type=Path,
        default=Path("data/push"),
        help="dataset (its test split, read only); synthetic scenes without one",
    )
    parser.add_argument("--models", type=Path, default=None, help="models folder (bundled)")
    parser.add_argument("--scenes", type=int, help="override: scenes per row")
    parser.add_argument("--repeats", type=int, help="override: timed runs per scene")
    parser.add_argument("--points", type=int, help="override: points per scene cloud (2048)")
    parser.add_argument("--train-steps", type=int, help="override: timed steps per trainer")
    parser.add_argument("--train-batch", type=int, help="override: all trainers' batch size")
    args = parser.parse_args(argv)
    base = QUICK if args.quick else FULL
    sizes = Sizes(
        scenes=args.scenes or base.scenes,
        repeats=args.repeats or base.repeats,
        points=args.points or base.points,
        train_steps=args.train_steps or base.train_steps,
        train_batch=args.train_batch or base.train_batch,
    )
    return args, sizes


def main(argv: Sequence[str] | None = None) -> None:
    args, sizes = parse(argv)
    started = time.perf_counter()
    threads_before = torch.get_num_threads()
    models = load_models(args.models)
    works, source = workloads(args.data, sizes)
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    command = " ".join(sys.argv[1:] if argv is None else argv)
    print(f"# Model benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    print(f"- command: python bench/models.py {command}".rstrip())
    print(f"- models: {args.models or 'bundled (models/weights)'}; repulsion {models.repulsion}")
    print(f"- scenes: {source}; {sizes}")
    print(f"- torch threads: {args.threads} (torch.set_num_threads)\n")
    print("Running latency ...", flush=True)
    latency = latency_section(models, works, args.threads, sizes)
    print("Running segmenters ...", flush=True)
    segmenting = segmenter_section(models, works, args.threads, sizes)
    print("Running training ...", flush=True)
    training = training_section(models, works, args.threads, sizes)
    set_torch_threads(threads_before)
    print("\n## (a) Inference latency, one scene per call\n")
    print(latency)
    print(
        f"\n{sizes.scenes} scenes per row (per object count; the segmentation network's row "
        f"takes them in turn from 1–4 objects), each timed {sizes.repeats}× after one warm-up "
        "call (median kept); p50/p90 over scenes. 'p50 / GT path p50': against the GT path of "
        "the same object count and threads, run in the same process. R path = segmentation (the "
        "default euclidean segmenter; table (b) has the others' cost) + "
        "recognition of each segment with ≥ 50 points + the GT path on the recognised objects; "
        "a scene where nothing is recognised is refused after recognition (still timed). "
        "'other load': average CPU use of other processes while the row ran, in cores."
    )
    print("\n## (b) Segmenters, one cloud per call\n")
    print(segmenting)
    print(
        "\nMatched mean IoU: Hungarian matching of each segmenter's labels to the true objects "
        "(points on no true object are ignored), mean over objects and clouds."
    )
    print("\n## (c) Training throughput\n")
    print(training)
    print(
        f"\nEach trainer's step (loss, backward, gradient clip where the trainer clips, "
        f"optimizer step) on one fixed batch, {sizes.train_steps} timed steps after one untimed; "
        "samples/s = batch / median step time. Batch sizes, points, learning rates: the "
        "trainers' defaults unless overridden; copies of the bundled networks are trained."
    )
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
