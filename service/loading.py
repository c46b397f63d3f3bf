"""Find and load the checkpoints of a models folder for the model core.

A models folder holds ``NAME.safetensors`` + ``NAME.json`` pairs (see
:mod:`sqpd.models.checkpoints`): ``dynamics`` (the SQPD-Net dynamics network, ours or the imported
official one) and ``repulsion`` (the learned balance β). Without a folder, the bundled models in
``sqpd/models/weights`` are used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor

from sqpd.client.schema import ModelInfo
from sqpd.models.checkpoints import (
    load_dynamics,
    load_recognition,
    load_repulsion_config,
    load_segmentation,
    read_sidecar,
)
from sqpd.models.nets.dynamics import DynamicsModel as DynamicsNetworkModel
from sqpd.models.pipeline import RPipeline
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import SEGMENTERS, make_segmenter
from sqpd.service.core import RecognizedScene

BUNDLED = Path(__file__).resolve().parent.parent / "models" / "weights"


def _numbers(metrics: object) -> dict[str, float]:
    """The numeric leaves of a sidecar's ``metrics``, flattened with dots."""
    out: dict[str, float] = {}

    def walk(prefix: str, value: object) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, int | float) and not isinstance(value, bool):
            out[prefix] = float(value)

    walk("", metrics)
    return out


class CheckpointDynamics:
    """A dynamics checkpoint, as the model core's ``DynamicsModel``."""

    def __init__(self, path: Path) -> None:
        self.model: DynamicsNetworkModel = load_dynamics(path)
        sidecar = read_sidecar(path)
        tensors = sidecar.get("tensors", {})
        self.info = ModelInfo(
            name="dynamics",
            loaded=True,
            version=str(tensors.get("sha256", ""))[:12] or None,
            architecture=f"{sidecar['architecture']['class']} "
            f"({tensors.get('parameters', '?')} parameters; SE(2)-equivariant SQPD-Net)",
            training_data_hash=(sidecar.get("data") or {}).get("hash"),
            metrics=_numbers(sidecar.get("metrics") or {}),
            input_shapes={"sizes": ["B", "N", 3], "exponents": ["B", "N", 2],
                          "positions": ["B", "N", 3], "quaternions": ["B", "N", 4],
                          "push_start": ["B", 3], "push_direction": ["B", 3]},
            output_shapes={"positions": ["B", "N", 3], "quaternions": ["B", "N", 4]},
            detail=None if sidecar.get("frame_adapter") is None
            else f"frame adapter {sidecar['frame_adapter']}",
        )  # fmt: skip

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        positions, quaternions = self.model.predict(scene, push_start, push_direction, table_z)
        return positions.to(scene.dtype), quaternions.to(scene.dtype)

    def warm_up(self) -> None:
        self.model.warm_up()


def _info(
    name: str, path: Path, inputs: dict[str, list[int | str]], outputs: dict[str, list[int | str]]
) -> ModelInfo:
    sidecar = read_sidecar(path)
    tensors = sidecar.get("tensors", {})
    return ModelInfo(
        name=name,
        loaded=True,
        version=str(tensors.get("sha256", ""))[:12] or None,
        architecture=f"{sidecar['architecture']['class']} ({tensors.get('parameters', '?')} "
        "parameters)",
        training_data_hash=(sidecar.get("data") or {}).get("hash"),
        metrics=_numbers(sidecar.get("metrics") or {}),
        input_shapes=inputs,
        output_shapes=outputs,
    )


class CheckpointRecognition:
    """Segmentation + recognition checkpoints, as the model core's ``RecognitionModel``.

    Clouds of different sizes are padded into one batch with a mask; each cloud's objects are
    the segments with at least 50 points, recognised and stood upright on the table (see
    :class:`~sqpd.models.pipeline.RPipeline`).
    """

    def __init__(self, segmentation: Path, recognition: Path) -> None:
        self.segmentation = load_segmentation(segmentation)
        self.pipeline = RPipeline(self.segmentation, load_recognition(recognition), None)
        self.segmenters = {name: make_segmenter(name, self.segmentation) for name in SEGMENTERS}
        self.infos = [
            _info("segmentation", segmentation, {"points": ["B", "P", 3]},
                  {"probabilities": ["B", "P", "K"]}),
            _info("recognition", recognition, {"points": ["K", 512, 3]},
                  {"size": ["K", 3], "exponents": ["K", 2], "position": ["K", 3],
                   "quaternion": ["K", 4]}),
        ]  # fmt: skip

    def recognize(
        self, clouds: Sequence[Tensor], table_z: Tensor, segmenter: str = "euclidean"
    ) -> list[RecognizedScene]:
        if segmenter not in self.segmenters:
            raise ValueError(f"segmenter must be one of {sorted(self.segmenters)}")
        longest = max(len(c) for c in clouds)
        batch = torch.zeros(len(clouds), longest, 3)
        mask = torch.zeros(len(clouds), longest, dtype=torch.bool)
        for b, cloud in enumerate(clouds):
            batch[b, : len(cloud)] = cloud
            mask[b, : len(cloud)] = True
        scene, counts = self.pipeline.recognize_with_counts(
            batch, table_z.double(), mask, self.segmenters[segmenter]
        )
        out = []
        for b in range(len(clouds)):
            keep = scene.mask[b]
            out.append(
                RecognizedScene(
                    sizes=scene.sizes[b][keep].float(),
                    exponents=scene.exponents[b][keep].float(),
                    positions=scene.positions[b][keep].float(),
                    quaternions=scene.quaternions[b][keep].float(),
                    num_points=counts[b][keep],
                )
            )
        return out

    def warm_up(self) -> None:
        cloud = torch.rand(256, 3) * 0.1
        self.recognize([cloud], torch.zeros(1), "refined")  # runs the network and the graph


def find_models(
    models_dir: Path | None, repulsion: RepulsionConfig
) -> tuple[
    CheckpointDynamics | None, CheckpointRecognition | None, RepulsionConfig, dict[str, str]
]:
    """Load what ``models_dir`` (or the bundled folder) holds.

    Returns:
        The dynamics model or None, the recognition model (segmentation + recognition) or None,
        the repulsion settings (β from a ``repulsion`` checkpoint when there is one), and why
        each absent model is absent.
    """
    folder = models_dir if models_dir is not None else BUNDLED
    if models_dir is not None and not models_dir.is_dir():
        raise FileNotFoundError(f"models folder {models_dir} does not exist")
    missing: dict[str, str] = {}
    dynamics = None
    if (folder / "dynamics.json").exists():
        dynamics = CheckpointDynamics(folder / "dynamics")
    else:
        missing["dynamics"] = f"no dynamics.json/.safetensors in {folder}"
    if (folder / "repulsion.json").exists():
        learned = load_repulsion_config(folder / "repulsion")
        repulsion = replace(repulsion, balance=learned.balance)
    recognition = None
    if (folder / "segmentation.json").exists() and (folder / "recognition.json").exists():
        recognition = CheckpointRecognition(folder / "segmentation", folder / "recognition")
    else:
        missing["recognition"] = (
            f"no segmentation.json and recognition.json in {folder} (R path unavailable)"
        )
    return dynamics, recognition, repulsion, missing
