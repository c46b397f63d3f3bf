"""Checkpoints: ``NAME.safetensors`` (the tensors) + ``NAME.json`` (a sidecar describing them).

Nothing is ever unpickled. The sidecar (format version 1) holds::

    {
      "format": "sqpd-checkpoint", "format_version": 1,
      "kind": "dynamics",                        # which network
      "architecture": {"class": "DynamicsNetwork", "config": {...}},
      "frame_adapter": null | {"official_table_z": 0.243},
      "data": {"seed": int | null, "hash": str | null},
      "training": {"command": str | null},
      "metrics": {...},                          # validation metrics
      "tensors": {"file": "NAME.safetensors", "sha256": "...", "count": 49,
                  "parameters": 972356, "shapes": {"ego.layers.0.weight": [64, 13], ...}},
      "extra": {...},                            # free-form provenance (e.g. an import's source)
      "pair_id": "..."                           # also in the tensors file's header metadata
    }

Saving is atomic for the pair (:func:`sqpd.models.file_pairs.write_pair`: both files written
and fsynced in a pending folder, then renamed); reading checks the pair id of the two files
(:func:`sqpd.models.file_pairs.read_pair_sidecar`), so an interrupted save gives the previous
checkpoint, the new one, or a clear error, never a mix. Checkpoints written before pair ids
(no id on either side) load as before.

Loading verifies the file's sha256 (a truncated or altered file is reported as corrupted), reads
it with safetensors, and compares the tensor names, shapes and dtypes with the model before
``load_state_dict``; every mismatch raises a ``ValueError`` that names the tensors.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypedDict, TypeVar, Unpack

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from sqpd.models.file_pairs import PAIR_ID, read_pair_sidecar, write_pair
from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsModel, DynamicsNetwork
from sqpd.models.nets.dynamics_encoding import FrameAdapter
from sqpd.models.nets.recognition import RecognitionConfig, RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationConfig, SegmentationNetwork
from sqpd.models.repulsion import RepulsionConfig

FORMAT = "sqpd-checkpoint"
FORMAT_VERSION = 1
DYNAMICS_KIND = "dynamics"
SEGMENTATION_KIND = "segmentation"
RECOGNITION_KIND = "recognition"
REPULSION_KIND = "repulsion"

_Network = TypeVar("_Network", bound=nn.Module)

#: The kind each network class is saved and loaded as.
_KINDS: dict[type[nn.Module], str] = {
    DynamicsNetwork: DYNAMICS_KIND,
    SegmentationNetwork: SEGMENTATION_KIND,
    RecognitionNetwork: RECOGNITION_KIND,
}


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for ``path`` given as ``NAME``, ``NAME.safetensors``
    or ``NAME.json``."""
    p = Path(path)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Provenance(TypedDict, total=False):
    """Where a checkpoint comes from, as its sidecar records it (every entry optional).

    Attributes:
        data_seed, data_hash: the training data's seed and content hash.
        command: the command line that produced the checkpoint.
        metrics: validation metrics (JSON-serialisable).
        extra: further provenance (JSON-serialisable).
    """

    data_seed: int | None
    data_hash: str | None
    command: str | None
    metrics: Mapping[str, Any] | None
    extra: Mapping[str, Any] | None


def save_checkpoint(
    path: str | Path,
    state_dict: Mapping[str, Tensor],
    *,
    kind: str,
    architecture: Mapping[str, Any],
    frame_adapter: Mapping[str, Any] | None = None,
    **provenance: Unpack[Provenance],
) -> tuple[Path, Path]:
    """Write ``NAME.safetensors`` and its ``NAME.json`` sidecar, as one atomic pair.

    Args:
        path: ``NAME`` (with or without a suffix); its folder is created.
        state_dict: the tensors (copied to contiguous CPU tensors, dtypes kept).
        kind: which network (e.g. ``"dynamics"``).
        architecture: ``{"class": ..., "config": {...}}`` to rebuild the network.
        frame_adapter: see :class:`~sqpd.models.nets.dynamics_encoding.FrameAdapter`.
        provenance: ``data_seed``, ``data_hash``, ``command``, ``metrics``, ``extra`` (see
            :class:`Provenance`).

    Returns:
        The two paths written.
    """
    tensor_path, sidecar_path = checkpoint_paths(path)
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state_dict.items()}
    metrics, extra = provenance.get("metrics"), provenance.get("extra")

    def write_tensors(target: Path, pair_id: str) -> None:
        save_file(tensors, str(target), metadata={"format": FORMAT, "kind": kind, PAIR_ID: pair_id})

    def sidecar(written: Path, pair_id: str) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "kind": kind,
            "architecture": dict(architecture),
            "frame_adapter": dict(frame_adapter) if frame_adapter else None,
            "data": {"seed": provenance.get("data_seed"), "hash": provenance.get("data_hash")},
            "training": {"command": provenance.get("command")},
            "metrics": dict(metrics) if metrics else {},
            "tensors": {
                "file": tensor_path.name,
                "sha256": _sha256(written),
                "count": len(tensors),
                "parameters": sum(t.numel() for t in tensors.values()),
                "shapes": {k: list(v.shape) for k, v in sorted(tensors.items())},
            },
            "extra": dict(extra) if extra else {},
        }

    write_pair(tensor_path, sidecar_path, write_tensors, sidecar)
    return tensor_path, sidecar_path


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """The sidecar of checkpoint ``path``, checked for format and version.

    Raises:
        FileNotFoundError: no sidecar.
        ValueError: not valid JSON, not an sqpd checkpoint, or a newer format version;
            :class:`~sqpd.models.file_pairs.MixedPairError` when the tensors file is of
            another save (see the module docstring).
    """
    tensor_path, sidecar_path = checkpoint_paths(path)
    if not sidecar_path.is_file():
        raise FileNotFoundError(f"checkpoint sidecar {sidecar_path} not found")
    return read_pair_sidecar(tensor_path, sidecar_path, _parse_sidecar)


def _parse_sidecar(sidecar_path: Path) -> dict[str, Any]:
    """One sidecar file, checked for format and version (see :func:`read_sidecar`)."""
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{sidecar_path}: corrupted checkpoint sidecar (not JSON: {exc})") from exc
    if not isinstance(sidecar, dict) or sidecar.get("format") != FORMAT:
        raise ValueError(f"{sidecar_path}: not an sqpd checkpoint sidecar (format != {FORMAT!r})")
    version = sidecar.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
        raise ValueError(
            f"{sidecar_path}: checkpoint format version {version!r} is not supported "
            f"(this code reads 1..{FORMAT_VERSION})"
        )
    return sidecar


def read_tensors(path: str | Path, verify_hash: bool = True) -> dict[str, Tensor]:
    """The tensors of checkpoint ``path`` (CPU), never unpickling anything.

    Args:
        path: the checkpoint (see :func:`checkpoint_paths`).
        verify_hash: compare the file's sha256 with the sidecar's first.

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: the file is corrupted (hash mismatch, truncated, bad header).
    """
    tensor_path, _ = checkpoint_paths(path)
    sidecar = read_sidecar(path)
    if not tensor_path.is_file():
        raise FileNotFoundError(f"checkpoint tensors {tensor_path} not found")
    if verify_hash:
        expected = sidecar.get("tensors", {}).get("sha256")
        actual = _sha256(tensor_path)
        if expected != actual:
            raise ValueError(
                f"{tensor_path}: corrupted checkpoint: sha256 {actual[:16]}… differs from the "
                f"sidecar's {str(expected)[:16]}… (truncated or modified file)"
            )
    try:
        return load_file(str(tensor_path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ValueError(
            f"{tensor_path}: corrupted checkpoint, cannot read tensors: {exc}"
        ) from exc


def check_state_dict(
    loaded: Mapping[str, Tensor], expected: Mapping[str, Tensor], source: str = "checkpoint"
) -> None:
    """Raise ValueError naming every missing, unexpected or mis-shaped (or mis-typed) tensor."""
    missing = sorted(set(expected) - set(loaded))
    unexpected = sorted(set(loaded) - set(expected))
    shapes = sorted(
        f"{k}: {source} {list(loaded[k].shape)} vs model {list(expected[k].shape)}"
        for k in set(loaded) & set(expected)
        if loaded[k].shape != expected[k].shape
    )
    dtypes = sorted(
        f"{k}: {source} {loaded[k].dtype} vs model {expected[k].dtype}"
        for k in set(loaded) & set(expected)
        if loaded[k].shape == expected[k].shape and loaded[k].dtype != expected[k].dtype
    )
    problems = []
    if missing:
        problems.append(f"missing tensors {missing}")
    if unexpected:
        problems.append(f"unexpected tensors {unexpected}")
    if shapes:
        problems.append(f"shape mismatches [{'; '.join(shapes)}]")
    if dtypes:
        problems.append(f"dtype mismatches [{'; '.join(dtypes)}]")
    if problems:
        raise ValueError(f"{source} does not match the model: " + ", ".join(problems))


def load_checkpoint(path: str | Path, model: nn.Module, verify_hash: bool = True) -> dict[str, Any]:
    """Load checkpoint ``path`` into ``model`` (bit-exact) and return its sidecar.

    Raises:
        ValueError: corrupted file, or names/shapes/dtypes differ (the message names them).
    """
    tensors = read_tensors(path, verify_hash=verify_hash)
    check_state_dict(tensors, model.state_dict(), source=str(checkpoint_paths(path)[0]))
    model.load_state_dict(tensors, strict=True)
    return read_sidecar(path)


def save_dynamics(
    path: str | Path,
    model: DynamicsModel,
    **provenance: Unpack[Provenance],
) -> tuple[Path, Path]:
    """Save a :class:`DynamicsModel` (network weights, config and frame adapter)."""
    return save_checkpoint(
        path,
        model.network.state_dict(),
        kind=DYNAMICS_KIND,
        architecture={"class": "DynamicsNetwork", "config": model.network.config.to_dict()},
        frame_adapter=model.adapter.to_sidecar(),
        **provenance,
    )


def _load_network(
    path: str | Path,
    network_class: type[_Network],
    config_class: type[DynamicsConfig | SegmentationConfig | RecognitionConfig],
    device: torch.device | str,
    verify_hash: bool,
) -> _Network:
    """Rebuild the network of checkpoint ``path`` and load its tensors, in eval mode on
    ``device``.

    The sidecar's ``kind`` must be the one ``network_class`` is saved as and its architecture
    class ``network_class``; the network is built from ``config_class.from_dict`` of the
    architecture's config.
    """
    kind = _KINDS[network_class]
    sidecar = read_sidecar(path)
    if sidecar.get("kind") != kind:
        raise ValueError(
            f"{checkpoint_paths(path)[1]}: kind {sidecar.get('kind')!r} is not {kind!r}"
        )
    architecture = sidecar.get("architecture") or {}
    if architecture.get("class") != network_class.__name__:
        raise ValueError(f"unsupported {kind} architecture {architecture.get('class')!r}")
    network = network_class(config_class.from_dict(architecture.get("config") or {}))
    load_checkpoint(path, network, verify_hash=verify_hash)
    return network.to(device).eval()


def load_dynamics(
    path: str | Path, device: torch.device | str = "cpu", verify_hash: bool = True
) -> DynamicsModel:
    """Rebuild a :class:`DynamicsModel` from its checkpoint (network from the sidecar's config,
    frame adapter from its ``frame_adapter`` entry), in eval mode on ``device``."""
    network = _load_network(path, DynamicsNetwork, DynamicsConfig, device, verify_hash)
    adapter = FrameAdapter.from_sidecar(read_sidecar(path).get("frame_adapter"))
    return DynamicsModel(network, adapter).to(device).eval()


def save_point_network(
    path: str | Path,
    network: SegmentationNetwork | RecognitionNetwork,
    **provenance: Unpack[Provenance],
) -> tuple[Path, Path]:
    """Save a segmentation or recognition network (kind ``"segmentation"``/``"recognition"``;
    the sidecar's architecture holds the class name and the nested config)."""
    kind = SEGMENTATION_KIND if isinstance(network, SegmentationNetwork) else RECOGNITION_KIND
    return save_checkpoint(
        path,
        network.state_dict(),
        kind=kind,
        architecture={"class": type(network).__name__, "config": network.config.to_dict()},
        **provenance,
    )


def load_segmentation(
    path: str | Path, device: torch.device | str = "cpu", verify_hash: bool = True
) -> SegmentationNetwork:
    """Rebuild a :class:`SegmentationNetwork` from its checkpoint, in eval mode on ``device``."""
    return _load_network(path, SegmentationNetwork, SegmentationConfig, device, verify_hash)


def load_recognition(
    path: str | Path, device: torch.device | str = "cpu", verify_hash: bool = True
) -> RecognitionNetwork:
    """Rebuild a :class:`RecognitionNetwork` from its checkpoint, in eval mode on ``device``."""
    return _load_network(path, RecognitionNetwork, RecognitionConfig, device, verify_hash)


def load_repulsion_config(path: str | Path, base: RepulsionConfig | None = None) -> RepulsionConfig:
    """``base`` (default ``RepulsionConfig()``) with the learned β of a repulsion checkpoint.

    β is the checkpoint's only learned value; the sidecar also records the settings it was
    trained with (``architecture.config``), but the other settings come from ``base``, so that
    the service and ``sqpd eval`` run the current defaults (or the operator's settings).
    """
    sidecar = read_sidecar(path)
    if sidecar.get("kind") != REPULSION_KIND:
        raise ValueError(f"{path}: kind {sidecar.get('kind')!r} is not {REPULSION_KIND!r}")
    balance = float(read_tensors(path)["balance"])
    return dataclasses.replace(base or RepulsionConfig(), balance=balance)


def copy_checkpoint(
    source: str | Path, destination: str | Path, note: str | None = None
) -> tuple[Path, Path]:
    """Copy a checkpoint under another name (e.g. a run's ``best`` into ``models/weights``).

    The tensors are verified and rewritten unchanged; the sidecar keeps everything (command,
    data hash, metrics) and records the source and ``note`` under ``extra``.
    """
    sidecar = read_sidecar(source)
    tensors = read_tensors(source)
    extra = dict(sidecar.get("extra") or {})
    extra["copied_from"] = str(checkpoint_paths(source)[0])
    if note is not None:
        extra["note"] = note
    return save_checkpoint(
        destination,
        tensors,
        kind=sidecar["kind"],
        architecture=sidecar["architecture"],
        frame_adapter=sidecar.get("frame_adapter"),
        data_seed=(sidecar.get("data") or {}).get("seed"),
        data_hash=(sidecar.get("data") or {}).get("hash"),
        command=(sidecar.get("training") or {}).get("command"),
        metrics=sidecar.get("metrics"),
        extra=extra,
    )
