"""Find and load the checkpoints of a models folder for the model core.

A models folder holds ``NAME.safetensors`` + ``NAME.json`` pairs (see
:mod:`sqpd.models.checkpoints`): ``dynamics`` (the SQPD-Net dynamics network, ours or the imported
official one), ``repulsion`` (the learned balance β), ``segmentation`` and ``recognition`` (the
R path). Without a folder, the bundled models in ``sqpd/models/weights`` are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from sqpd.client.schema import ModelInfo
from sqpd.models import BUNDLED_WEIGHTS
from sqpd.models.checkpoints import (
    load_dynamics,
    load_recognition,
    load_repulsion_config,
    load_segmentation,
    read_sidecar,
)
from sqpd.models.nets.dynamics import DynamicsModel
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.repulsion import RepulsionConfig

BUNDLED = BUNDLED_WEIGHTS

_SCENE_SHAPES: dict[str, list[int | str]] = {
    "sizes": ["B", "N", 3], "exponents": ["B", "N", 2],
    "positions": ["B", "N", 3], "quaternions": ["B", "N", 4],
}  # fmt: skip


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


def checkpoint_info(
    name: str,
    path: Path,
    inputs: dict[str, list[int | str]],
    outputs: dict[str, list[int | str]],
    note: str = "",
) -> ModelInfo:
    """The ``/v1/models`` entry of a checkpoint, from its sidecar."""
    sidecar = read_sidecar(path)
    tensors = sidecar.get("tensors", {})
    adapter = sidecar.get("frame_adapter")
    return ModelInfo(
        name=name,
        loaded=True,
        version=str(tensors.get("sha256", ""))[:12] or None,
        architecture=f"{sidecar['architecture']['class']} ({tensors.get('parameters', '?')} "
        f"parameters{note})",
        training_data_hash=(sidecar.get("data") or {}).get("hash"),
        metrics=_numbers(sidecar.get("metrics") or {}),
        input_shapes=inputs,
        output_shapes=outputs,
        detail=None if adapter is None else f"frame adapter {adapter}",
    )


@dataclass
class LoadedModels:
    """What a models folder provides.

    Attributes:
        dynamics: the dynamics model, or None (predict and rollout unavailable).
        segmentation, recognition: the R path's networks, or None (both or neither).
        repulsion: the repulsion settings, with β from a ``repulsion`` checkpoint if any.
        infos: the ``/v1/models`` entry of each loaded checkpoint.
        missing: why each absent model is absent (model name → reason).
    """

    dynamics: DynamicsModel | None
    segmentation: SegmentationNetwork | None
    recognition: RecognitionNetwork | None
    repulsion: RepulsionConfig
    infos: list[ModelInfo] = field(default_factory=list)
    missing: dict[str, str] = field(default_factory=dict)


def find_models(models_dir: Path | None, repulsion: RepulsionConfig) -> LoadedModels:
    """Load what ``models_dir`` (or the bundled folder) holds; ``repulsion`` gives every
    setting but β when the folder has a ``repulsion`` checkpoint."""
    folder = models_dir if models_dir is not None else BUNDLED
    if models_dir is not None and not models_dir.is_dir():
        raise FileNotFoundError(f"models folder {models_dir} does not exist")
    loaded = LoadedModels(None, None, None, repulsion)
    if (folder / "dynamics.json").exists():
        loaded.dynamics = load_dynamics(folder / "dynamics")
        loaded.infos.append(
            checkpoint_info(
                "dynamics", folder / "dynamics",
                {**_SCENE_SHAPES, "push_start": ["B", 3], "push_direction": ["B", 3]},
                {"positions": ["B", "N", 3], "quaternions": ["B", "N", 4]},
                note="; SE(2)-equivariant SQPD-Net",
            )
        )  # fmt: skip
    else:
        loaded.missing["dynamics"] = f"no dynamics.json/.safetensors in {folder}"
    if (folder / "repulsion.json").exists():
        loaded.repulsion = load_repulsion_config(folder / "repulsion", repulsion)
    if (folder / "segmentation.json").exists() and (folder / "recognition.json").exists():
        loaded.segmentation = load_segmentation(folder / "segmentation")
        loaded.recognition = load_recognition(folder / "recognition")
        loaded.infos += [
            checkpoint_info("segmentation", folder / "segmentation", {"points": ["B", "P", 3]},
                            {"probabilities": ["B", "P", "K"]}),
            checkpoint_info("recognition", folder / "recognition", {"points": ["K", 512, 3]},
                            {"size": ["K", 3], "exponents": ["K", 2], "position": ["K", 3],
                             "quaternion": ["K", 4]}),
        ]  # fmt: skip
    else:
        loaded.missing["recognition"] = (
            f"no segmentation.json and recognition.json in {folder} (R path unavailable)"
        )
    return loaded


__all__ = ["BUNDLED", "LoadedModels", "checkpoint_info", "find_models"]
