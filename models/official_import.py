"""Import the released SQPD-Net 2D motion checkpoint into our format (never bundled: no licence).

The official file (``motion_2d_model_best.pkl``) is a PyTorch zip archive holding
``{"epoch", "iter", "model_state"}``; it is read with ``torch.load(..., weights_only=True)`` so
no arbitrary object is unpickled. Its keys carry the wrapper prefix ``motion_module.``, which is
stripped; then the block prefixes are renamed by :data:`OFFICIAL_KEY_PREFIXES` (the layer
indices inside each block are the same, all shapes identical). The official network reads
absolute heights with its table top at z = 0.243 m, so the sidecar records
``frame_adapter: {"official_table_z": 0.243}`` and :func:`sqpd.models.checkpoints.load_dynamics`
adds 0.243 m to our table-relative heights before they enter it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor

from sqpd.models.checkpoints import check_state_dict, save_dynamics
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import FrameAdapter

OFFICIAL_PREFIX = "motion_module."
#: Table top of the official simulator, metres (spec §4.1); the official network's height frame.
OFFICIAL_TABLE_Z = 0.243
#: official block prefix → ours (after stripping ``motion_module.``).
OFFICIAL_KEY_PREFIXES: dict[str, str] = {
    "net_ego.net.": "ego.layers.",
    "net_global_1.net.": "scene_point.layers.",
    "net_global_2.net.": "scene_global.layers.",
    "net_action.net.": "action.layers.",
    "net_motion_position.net.": "position_head.layers.",
    "net_motion_orientation.net.": "orientation_head.layers.",
}


def rename_official_key(key: str) -> str:
    """Our state-dict key for an official one (with or without ``motion_module.``)."""
    stripped = key.removeprefix(OFFICIAL_PREFIX)
    for official, ours in OFFICIAL_KEY_PREFIXES.items():
        if stripped.startswith(official):
            return ours + stripped[len(official) :]
    raise ValueError(f"unknown official motion-network key {key!r}")


def convert_official_state(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The official motion ``model_state`` renamed to our :class:`DynamicsNetwork` keys,
    checked against the official-dimension network (ValueError naming any mismatch)."""
    ours = {rename_official_key(k): v.detach().to("cpu", torch.float32) for k, v in state.items()}
    check_state_dict(ours, DynamicsNetwork(DynamicsConfig()).state_dict(), source="official file")
    return ours


def read_official_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], dict[str, int]]:
    """Read the official .pkl safely (``weights_only=True``).

    Returns:
        ``(our_state_dict, {"epoch": ..., "iter": ...})``.

    Raises:
        FileNotFoundError: no file. ValueError: not a readable official motion checkpoint.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"official checkpoint {p} not found")
    try:
        raw = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for bad or unsafe archives
        raise ValueError(f"{p}: cannot read as a weights-only PyTorch checkpoint: {exc}") from exc
    if not isinstance(raw, dict) or not isinstance(raw.get("model_state"), Mapping):
        raise ValueError(f"{p}: expected a dict with a 'model_state' entry")
    info = {k: int(raw[k]) for k in ("epoch", "iter") if isinstance(raw.get(k), int)}
    return convert_official_state(raw["model_state"]), info


def import_official(
    path: str | Path, out_dir: str | Path, name: str = "dynamics", command: str | None = None
) -> tuple[Path, Path]:
    """Convert the official motion checkpoint to ``out_dir/name.{safetensors,json}``.

    Args:
        path: the official ``motion_2d_model_best.pkl``.
        out_dir: destination folder (created).
        name: checkpoint name; ``dynamics`` makes it the folder's dynamics model.
        command: the command line to record in the sidecar.

    Returns:
        The two paths written.
    """
    state, info = read_official_checkpoint(path)
    network = DynamicsNetwork(DynamicsConfig())
    network.load_state_dict(state, strict=True)
    model = DynamicsModel(network, FrameAdapter(height_offset=OFFICIAL_TABLE_Z))
    source_sha = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return save_dynamics(
        Path(out_dir) / name,
        model,
        command=command if command is not None else f"sqpd models import-official {path}",
        extra={
            "source": "official SQPD-Net release, pretrained/sqpdnet_2d_motion_only_config",
            "source_file": Path(path).name,
            "source_sha256": source_sha,
            "source_epoch": info.get("epoch"),
            "source_iter": info.get("iter"),
            "key_rename": {"strip_prefix": OFFICIAL_PREFIX, **OFFICIAL_KEY_PREFIXES},
            "licence": "none published; do not redistribute these weights",
        },
    )
