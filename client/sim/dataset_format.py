"""The on-disk pushing dataset, format ``sqpd-push`` version 1 (no torch, no mujoco needed).

Layout of a dataset folder::

    manifest.json          format, version, seed, generation settings, splits, shards, hashes
    generation.json        the settings, written first (a resumed run must match it)
    <split>/shard-00000.npz, shard-00000.json (sidecar: records, scenes, sha256), ...

A shard is an uncompressed ``.npz`` (a zip of ``.npy`` members, readable with ``numpy.load``)
written with fixed zip timestamps, so the same seed gives byte-identical files. Each member
stacks one field over the shard's records (one record = one push), in scene then step order;
``read_shard`` memory-maps the members, so a loader touches only the rows it reads.

Fields (R = records in the shard, O = 4 object slots, P = cloud points, S = surface samples per
object, C = cameras). Frames: world = robot base frame, metres; quaternions (x, y, z, w).
Object slots beyond ``n_objects`` are padding (kind 0, zeros, quaternion (0, 0, 0, 1)).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FORMAT_NAME = "sqpd-push"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SETTINGS = "generation.json"

TABLE_Z = 0.243
"""Height of the table top in every scene of format version 1 (world frame, m); it equals
``sqpd.client.sim.world.TABLE_TOP``."""

STATUS_NAMES = {0: "ok", 1: "tipped", 2: "dropped", 3: "left_workspace", 4: "no_start"}
KIND_NAMES = {0: "none", 1: "box", 2: "cylinder"}

RECORD_FIELDS: dict[str, tuple[str, str, str]] = {
    # name: (dtype, shape per record, meaning)
    "scene_index": ("int64", "()", "index of the scene within its split"),
    "step": ("int16", "()", "index of the push within the scene's sequence"),
    "status": ("int8", "()", "push outcome, see STATUS_NAMES; only 0 (ok) is clean data"),
    "moved": ("bool", "()", "some object moved > 1 mm or turned > 1 deg"),
    "n_objects": ("int8", "()", "objects in the scene (1..O)"),
    "object_kind": ("int8", "(O,)", "0 none, 1 box, 2 cylinder"),
    "object_dims": ("float64", "(O, 3)", "box full extents / cylinder (r, r, h), m"),
    "sq_size": ("float64", "(O, 3)", "ground-truth superquadric a1..a3, m"),
    "sq_exponents": ("float64", "(O, 2)", "ground-truth (e1, e2): box (0.2, 0.2), cyl (0.2, 1.0)"),
    "friction": ("float64", "(O,)", "sliding friction of each object"),
    "density": ("float64", "(O,)", "kg/m^3"),
    "mass": ("float64", "(O,)", "kg"),
    "positions_before": ("float64", "(O, 3)", "object centres before the push, world, m"),
    "quaternions_before": ("float64", "(O, 4)", "orientations before, xyzw"),
    "positions_after": ("float64", "(O, 3)", "object centres after the push and settling, m"),
    "quaternions_after": ("float64", "(O, 4)", "orientations after, xyzw"),
    "push_object": ("int8", "()", "object the push aims at (its centre is on the line); -1 none"),
    "push_direction_index": ("int8", "()", "k, direction angle k*pi/4; -1 none"),
    "push_angle": ("float64", "()", "push direction angle about world z, rad"),
    "push_offset": ("float64", "()", "extra start distance, m (0, 0.02, 0.04 or 0.06)"),
    "push_start": ("float64", "(3,)", "pusher tip centre at the start, world, m"),
    "push_direction": ("float64", "(3,)", "unit push direction, world"),
    "push_distance": ("float64", "()", "pusher travel, m"),
    "push_speed": ("float64", "()", "pusher speed, m/s"),
    "cloud_before": ("float32", "(P, 3)", "camera points before the push, world, m"),
    "labels_before": ("int8", "(P,)", "0 table (if kept), i + 1 = object i"),
    "cloud_raw_count_before": ("int32", "()", "points before resampling to P"),
    "visible_points_before": ("int32", "(O,)", "raw points seen of each object before"),
    "cloud_after": ("float32", "(P, 3)", "camera points after the push, world, m"),
    "labels_after": ("int8", "(P,)", "labels of cloud_after; all -1 when the scan was empty"),
    "cloud_raw_count_after": ("int32", "()", "points before resampling to P"),
    "visible_points_after": ("int32", "(O,)", "raw points seen of each object after"),
    "surface_points": ("float32", "(O, S, 3)", "true-surface samples, before pose, world, m"),
    "surface_normals": ("float32", "(O, S, 3)", "outward unit normals of surface_points, world"),
    "camera_intrinsics": ("float64", "(C, 3, 3)", "pinhole K of each camera, px"),
    "camera_extrinsics": ("float64", "(C, 4, 4)", "camera-to-world transform, OpenCV axes"),
}  # fmt: skip

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def stack_records(records: list[dict[str, NDArray[Any]]]) -> dict[str, NDArray[Any]]:
    """Stack per-record arrays into per-field arrays with a leading record axis."""
    if not records:
        raise ValueError("a shard needs at least one record")
    missing = set(RECORD_FIELDS) - set(records[0])
    if missing:
        raise ValueError(f"records lack fields {sorted(missing)}")
    return {
        name: np.stack([r[name] for r in records]).astype(RECORD_FIELDS[name][0], copy=False)
        for name in RECORD_FIELDS
    }


def write_shard(path: Path, arrays: dict[str, NDArray[Any]]) -> str:
    """Write ``arrays`` as a deterministic uncompressed .npz (atomically); return its sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)
    return file_sha256(path)


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_shard(path: Path, mmap: bool = True) -> dict[str, NDArray[Any]]:
    """Arrays of a shard, memory-mapped (read-only) when ``mmap`` and the members are stored."""
    out: dict[str, NDArray[Any]] = {}
    with zipfile.ZipFile(path) as zf, path.open("rb") as f:
        for info in zf.infolist():
            name = info.filename.removesuffix(".npy")
            if not mmap or info.compress_type != zipfile.ZIP_STORED:
                with zf.open(info) as member:
                    out[name] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            f.seek(info.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise ValueError(f"{path}: corrupt zip member {info.filename}")
            name_len = int.from_bytes(local[26:28], "little")
            extra_len = int.from_bytes(local[28:30], "little")
            f.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            out[name] = np.memmap(
                path,
                dtype=dtype,
                mode="r",
                offset=f.tell(),
                shape=shape,
                order="F" if fortran else "C",
            )
    return out


def write_json(path: Path, content: dict[str, Any]) -> None:
    """Write JSON atomically, keys sorted (stable across runs)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(content, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_manifest(root: Path) -> dict[str, Any]:
    """The manifest of a finished dataset; checks format name and version."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a finished sqpd-push dataset")
    manifest: dict[str, Any] = json.loads(path.read_text())
    if manifest.get("format") != FORMAT_NAME:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
    if manifest.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: version {manifest.get('version')}, this code reads {FORMAT_VERSION}"
        )
    return manifest


def field_table() -> dict[str, dict[str, str]]:
    """RECORD_FIELDS as JSON-ready {name: {dtype, shape, doc}} (stored in the manifest)."""
    return {k: {"dtype": d, "shape": s, "doc": m} for k, (d, s, m) in RECORD_FIELDS.items()}
