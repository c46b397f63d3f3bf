"""Find and load the checkpoints of a models folder for the model core.

A models folder holds ``NAME.safetensors`` + ``NAME.json`` pairs (see
:mod:`sqpd.models.checkpoints`): ``dynamics`` (the SQPD-Net dynamics network, ours or the imported
official one) and ``repulsion`` (the learned balance β). Without a folder, the bundled models in
``sqpd/models/weights`` are used.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from torch import Tensor

from sqpd.client.schema import ModelInfo
from sqpd.models.checkpoints import load_dynamics, read_sidecar
from sqpd.models.nets.dynamics import DynamicsModel as DynamicsNetworkModel
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import SceneBatch
from sqpd.models.train_repulsion import load_repulsion_config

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


def find_models(
    models_dir: Path | None, repulsion: RepulsionConfig
) -> tuple[CheckpointDynamics | None, RepulsionConfig, dict[str, str]]:
    """Load what ``models_dir`` (or the bundled folder) holds.

    Returns:
        The dynamics model or None, the repulsion settings (β from a ``repulsion`` checkpoint
        when there is one), and why each absent model is absent.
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
    missing["recognition"] = (
        "the segmentation and recognition networks are not trained yet (R path unavailable)"
    )
    return dynamics, repulsion, missing
