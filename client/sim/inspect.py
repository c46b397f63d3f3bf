"""Looking at a dataset: statistics per split and a PNG sheet of scenes seen from above.

The sheet shows, for each scene, the cloud before and after the push (coloured by label) over the
objects' true footprints, with the push drawn as an arrow (world x, y in metres, like thesis
Figure 4.6). Needs matplotlib (Agg backend), not mujoco.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt


def _shards(root: Path, manifest: dict[str, Any], split: str) -> list[dict[str, NDArray[Any]]]:
    if split not in manifest["splits"]:
        raise ValueError(f"split {split!r} not in {root} (has {sorted(manifest['splits'])})")
    return [fmt.read_shard(root / s["file"]) for s in manifest["splits"][split]["shards"]]


def _concat(shards: list[dict[str, NDArray[Any]]], key: str) -> NDArray[Any]:
    return np.concatenate([np.asarray(s[key]) for s in shards])


def split_statistics(root: Path, split: str) -> dict[str, Any]:
    """Counts and fractions for one split (see ``dataset_statistics``)."""
    root = Path(root)
    manifest = fmt.read_manifest(root)
    shards = _shards(root, manifest, split)
    status = _concat(shards, "status")
    moved = _concat(shards, "moved")
    n_obj = _concat(shards, "n_objects")
    pushed = status != 4
    p0, p1 = _concat(shards, "positions_before"), _concat(shards, "positions_after")
    idx = np.maximum(_concat(shards, "push_object").astype(np.int64), 0)
    rows = np.arange(len(idx))
    disp = np.linalg.norm(p1[rows, idx] - p0[rows, idx], axis=1)[pushed & (status == 0)]
    vis = _concat(shards, "visible_points_before")
    slot = np.arange(vis.shape[1])[None, :] < n_obj[:, None]
    return {
        "records": len(status),
        "scenes": len(np.unique(_concat(shards, "scene_index"))),
        "objects": {
            int(k): int(v) for k, v in zip(*np.unique(n_obj, return_counts=True), strict=True)
        },
        "status": {
            fmt.STATUS_NAMES[int(k)]: int(v)
            for k, v in zip(*np.unique(status, return_counts=True), strict=True)
        },
        "moved_fraction": float(moved[pushed].mean()) if pushed.any() else 0.0,
        "ok_fraction": float((status == 0).mean()),
        "pushed_object_displacement_m": {
            "mean": float(disp.mean()) if disp.size else 0.0,
            "max": float(disp.max()) if disp.size else 0.0,
        },
        "raw_points_per_cloud": {
            "min": int(_concat(shards, "cloud_raw_count_before").min()),
            "median": float(np.median(_concat(shards, "cloud_raw_count_before"))),
        },
        "visible_points_per_object": {
            "min": int(vis[slot].min()),
            "median": float(np.median(vis[slot])),
        },
    }


def dataset_statistics(root: Path) -> dict[str, Any]:
    """Statistics of every split: records, scenes, object counts, statuses, moved fraction,
    displacement of the pushed object (m), raw and per-object camera point counts."""
    manifest = fmt.read_manifest(Path(root))
    return {
        "format": f"{manifest['format']} v{manifest['version']}",
        "seed": manifest["seed"],
        "splits": {name: split_statistics(Path(root), name) for name in manifest["splits"]},
    }


_COLOURS = ("0.6", "tab:blue", "tab:orange", "tab:green", "tab:red")


def _footprint(
    kind: int, dims: NDArray[Any], pos: NDArray[Any], quat: NDArray[Any]
) -> NDArray[Any]:
    x, y, z, w = quat
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    if kind == 1:
        hx, hy = dims[0] / 2, dims[1] / 2
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [hx, hy]])
    else:
        a = np.linspace(0, 2 * np.pi, 41)
        local = dims[0] * np.stack([np.cos(a), np.sin(a)], axis=1)
    c, s = np.cos(yaw), np.sin(yaw)
    out: NDArray[Any] = local @ np.array([[c, s], [-s, c]]) + pos[:2]
    return out


def contact_sheet(root: Path, split: str, out: Path, scenes: int = 8) -> Path:
    """Write a PNG of the split's first ``scenes`` records, before and after, seen from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    if scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    manifest = fmt.read_manifest(root)
    shards = _shards(root, manifest, split)
    keys = (
        "n_objects",
        "object_kind",
        "object_dims",
        "status",
        "push_start",
        "push_direction",
        "push_distance",
        "cloud_before",
        "labels_before",
        "cloud_after",
        "labels_after",
        "positions_before",
        "quaternions_before",
        "positions_after",
        "quaternions_after",
    )
    data = {k: _concat(shards, k)[:scenes] for k in keys}
    rows = len(data["status"])
    fig, axes = plt.subplots(rows, 2, figsize=(6, 3 * rows), squeeze=False)
    for r in range(rows):
        n = int(data["n_objects"][r])
        for c, tag in enumerate(("before", "after")):
            ax = axes[r, c]
            pts, lab = data[f"cloud_{tag}"][r], data[f"labels_{tag}"][r]
            ax.scatter(pts[:, 0], pts[:, 1], s=0.5, c=[_COLOURS[int(k) % 5] for k in lab])
            for i in range(n):
                fp = _footprint(
                    int(data["object_kind"][r, i]),
                    data["object_dims"][r, i],
                    data[f"positions_{tag}"][r, i],
                    data[f"quaternions_{tag}"][r, i],
                )
                ax.plot(fp[:, 0], fp[:, 1], color=_COLOURS[i + 1], lw=0.8)
            start, d = data["push_start"][r], data["push_direction"][r]
            if np.all(np.isfinite(start)):
                dist = float(data["push_distance"][r])
                ax.arrow(start[0], start[1], d[0] * dist, d[1] * dist, width=0.002, color="k")
            ax.set_xlim(0.149, 0.661)
            ax.set_ylim(-0.256, 0.256)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            status = fmt.STATUS_NAMES[int(data["status"][r])]
            ax.set_title(f"{split} #{r} {tag}" + (f" ({status})" if c else ""), fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
