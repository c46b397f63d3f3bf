"""``sqpd train recognition``: fit the SQPD-Net recognition network on the dataset's objects.

Samples: every object i of every clean record whose ground-truth points
``cloud_before[labels_before == i + 1]`` (world frame, metres) number at least ``min_points``
(100). Their points are held once, packed, in memory; each training step resamples every object's
cloud to ``points`` (512) points with the seeded generator (without replacement when the object
has that many, else every point once and the rest repeated), validation uses one fixed
resampling drawn once from ``seed``. The target is the object's ``surface_points[i]`` (S, 3),
world frame at the before pose.

Loss: :func:`~sqpd.models.nets.recognition.recognition_loss` with ``length_unit = out.scale``
(the official loss in units of the cloud's bounding-box diagonal). Validation every epoch: the
same loss in m² (the selection metric: lowest is kept as ``best``), the normalised loss, and the
mean position error of the predicted centre against ``positions_before`` (cm, 3-D).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from sqpd.models.checkpoints import save_point_network
from sqpd.models.data import load_split_arrays
from sqpd.models.nets.recognition import RecognitionConfig, RecognitionNetwork, recognition_loss
from sqpd.models.training.common import Monitor, PointTrainConfig, check_positive, fit, set_seed


@dataclass(frozen=True)
class RecognitionTrainConfig(PointTrainConfig):
    """Settings of a recognition training run.

    The shared settings are :class:`PointTrainConfig`'s, with other defaults: ``batch_size``
    32 objects per step and ``points`` 512 per object cloud; ``preset`` "small" is
    :meth:`RecognitionConfig.small`.

    Attributes:
        min_points: skip objects with fewer ground-truth points in ``cloud_before``.
        grad_clip: gradient-norm clip.
    """

    batch_size: int = 32
    points: int = 512
    min_points: int = 100
    grad_clip: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {self.min_points}")
        check_positive("grad_clip", self.grad_clip)

    def network_config(self) -> RecognitionConfig:
        """The network's dimensions for :attr:`preset`."""
        return RecognitionConfig.small() if self.preset == "small" else RecognitionConfig()


@dataclass(frozen=True)
class ObjectSamples:
    """The objects of a split, their points packed.

    Attributes:
        points: (T, 3) float32 every sample's points one after the other, world, metres.
        offsets: (M,) int64 where sample m's points start in ``points``.
        counts: (M,) int64 how many points sample m has (≥ ``min_points``).
        surface: (M, S, 3) float32 true-surface samples, world frame at the before pose, metres.
        positions: (M, 3) float32 true centres before the push, world, metres.
        scene: (M,) int64 the record each sample comes from. slot: (M,) int64 its object index.
    """

    points: Tensor
    offsets: Tensor
    counts: Tensor
    surface: Tensor
    positions: Tensor
    scene: Tensor
    slot: Tensor

    def __len__(self) -> int:
        return int(self.counts.shape[0])


def load_object_samples(
    data: str | Path, split: str, limit: int | None = None, min_points: int = 100
) -> ObjectSamples:
    """Every object of ``split`` (at most ``limit`` scenes) with at least ``min_points`` points."""
    arrays = load_split_arrays(
        data, split, ("cloud_before", "labels_before", "surface_points", "positions_before")
    )
    if limit is not None:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    clouds, labels = arrays["cloud_before"].float(), arrays["labels_before"].long()
    slots = arrays["surface_points"].shape[1]
    n_scenes, p = labels.shape
    valid = (labels >= 1) & (labels <= slots)
    keys = (torch.arange(n_scenes)[:, None] * slots + labels - 1).expand(n_scenes, p)[valid]
    order = torch.sort(keys, stable=True).indices
    packed = clouds[valid][order]
    per_key = torch.bincount(keys, minlength=n_scenes * slots)
    starts = torch.cumsum(per_key, 0) - per_key
    real = torch.arange(slots)[None, :] < arrays["n_objects"].long()[:, None]
    keep = torch.nonzero((per_key >= min_points) & real.reshape(-1)).squeeze(1)
    scene, slot = keep // slots, keep % slots
    return ObjectSamples(
        points=packed,
        offsets=starts[keep],
        counts=per_key[keep],
        surface=arrays["surface_points"][scene, slot].float(),
        positions=arrays["positions_before"][scene, slot].float(),
        scene=scene,
        slot=slot,
    )


def resample(
    samples: ObjectSamples, index: Tensor, points: int, generator: torch.Generator
) -> Tensor:
    """(len(index), points, 3) clouds of samples ``index``: a random subset of each object's
    points without replacement when it has ≥ ``points``, else all of them and then repeats."""
    counts, offsets = samples.counts[index], samples.offsets[index]
    width = int(counts.max())
    keys = torch.rand(len(index), width, generator=generator)
    keys = keys.masked_fill(torch.arange(width)[None, :] >= counts[:, None], 2.0)
    order = keys.argsort(dim=1)
    column = torch.arange(points)[None, :] % counts[:, None]
    return samples.points[offsets[:, None] + order.gather(1, column)]


def evaluate_recognition(
    network: RecognitionNetwork,
    clouds: Tensor,
    samples: ObjectSamples,
    device: str,
    batch_size: int = 64,
) -> dict[str, float]:
    """Validation figures on fixed ``clouds`` (M, N, 3) of ``samples``: the loss in m² and in
    units of the cloud diagonal, and the mean centre error (cm)."""
    network.eval()
    loss_m2 = loss_unit = error = 0.0
    with torch.no_grad():
        for k in range(0, len(samples), batch_size):
            out = network(clouds[k : k + batch_size].to(device))
            surface = samples.surface[k : k + batch_size].to(device)
            args = (out.size, out.exponents, out.position, out.quaternion, surface)
            m = len(surface)
            loss_m2 += float(recognition_loss(*args)) * m
            loss_unit += float(recognition_loss(*args, length_unit=out.scale)) * m
            truth = samples.positions[k : k + batch_size].to(device)
            error += float((out.position - truth).norm(dim=-1).sum())
    count = max(len(samples), 1)
    return {
        "loss_m2": loss_m2 / count,
        "loss_normalised": loss_unit / count,
        "position_error_cm": 100.0 * error / count,
    }


#: The best checkpoint has the lowest validation loss in m².
MONITOR = Monitor(
    metric="loss_m2",
    maximise=False,
    rate_column="objects_per_s",
    best_format="{:.3e} m²",
    epoch_format=(
        "train loss {train_loss:.4e}, val loss {val_loss_m2:.3e} m², "
        "position {val_position_error_cm:.2f} cm{mark} ({objects_per_s:.1f} objects/s)"
    ),
)


def train_recognition(config: RecognitionTrainConfig, command: str | None = None) -> Path:
    """Train (or resume) a recognition network; return the path of the best checkpoint
    (no suffix)."""
    generator = set_seed(config.seed)
    print(f"loading {config.data} ...", flush=True)
    train = load_object_samples(config.data, "train", config.max_train, config.min_points)
    val = load_object_samples(config.data, "val", config.max_val, config.min_points)
    if len(train) == 0 or len(val) == 0:
        raise ValueError(
            f"no objects with >= {config.min_points} points (train {len(train)}, val {len(val)})"
        )
    val_clouds = resample(
        val, torch.arange(len(val)), config.points, torch.Generator().manual_seed(config.seed + 1)
    )
    print(f"train: {len(train)} objects; val: {len(val)} objects", flush=True)
    network = RecognitionNetwork(config.network_config()).to(config.device)
    optimizer = torch.optim.Adam(network.parameters(), lr=config.lr)

    def batch_loss(batch: Tensor, rows: slice) -> Tensor:
        idx = batch[rows]
        clouds = resample(train, batch, config.points, generator)[rows]
        result = network(clouds.to(config.device))
        return recognition_loss(
            result.size,
            result.exponents,
            result.position,
            result.quaternion,
            train.surface[idx].to(config.device),
            length_unit=result.scale,
        )

    return fit(
        config,
        network,
        optimizer,
        generator,
        command=command,
        samples=len(train),
        batch_loss=batch_loss,
        validate=lambda: evaluate_recognition(network, val_clouds, val, config.device),
        save_best=lambda path, provenance: save_point_network(path, network, **provenance),
        monitor=MONITOR,
        grad_clip=config.grad_clip,
    )
