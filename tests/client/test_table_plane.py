"""The table-plane fit shared by DepthCamera and the service: a table is found and removed, a
box's top face or a cloud that is all plane is not taken for one."""

from __future__ import annotations

import numpy as np

from sqpd.client.table_plane import above_plane, find_table, fit_plane

TABLE = 0.243


def _box(rng: np.random.Generator, centre: tuple[float, float], n: int) -> np.ndarray:
    """Points on the top face and the sides of a 6 x 6 x 8 cm box on the table."""
    pts = rng.uniform(-1, 1, size=(n, 3)) * [0.03, 0.03, 0.04]
    pts[: n // 2, 2] = 0.04
    side = np.arange(n // 2, n)
    axis = side % 2
    pts[side, axis] = np.sign(pts[side, axis]) * 0.03
    out: np.ndarray = pts + np.array([centre[0], centre[1], TABLE + 0.04])
    return out


def _table(rng: np.random.Generator, n: int, tilt: float = 0.0) -> np.ndarray:
    xy = rng.uniform([0.2, -0.3], [0.8, 0.3], size=(n, 2))
    z = TABLE + tilt * (xy[:, 0] - 0.5) + rng.normal(0.0, 0.001, n)
    return np.column_stack([xy, z])


def test_a_table_is_found_and_removed_leaving_the_objects() -> None:
    rng = np.random.default_rng(0)
    objects = np.concatenate([_box(rng, (0.4, 0.0), 800), _box(rng, (0.55, 0.1), 800)])
    cloud = np.concatenate([_table(rng, 6000, tilt=0.05), objects]).astype(np.float32)
    plane = find_table(cloud)
    assert plane is not None
    assert abs(plane.z_at(0.5, 0.0) - TABLE) < 1e-3
    assert plane.share > 0.7
    kept = above_plane(cloud, plane)
    assert len(objects) * 0.95 < len(kept) <= len(objects)
    assert plane.heights(kept).min() > 0.005  # the clearance above the (tilted) plane


def test_object_clouds_without_a_table_are_left_alone() -> None:
    rng = np.random.default_rng(1)
    box = _box(rng, (0.4, 0.0), 1200).astype(np.float32)
    top = fit_plane(box)
    assert top is not None
    assert abs(top.z_at(0.4, 0.0) - (TABLE + 0.08)) < 1e-3  # the top face is the best plane
    assert find_table(box) is None  # but the box's sides lie below it: not a table
    only_plane = _table(rng, 500).astype(np.float32)
    assert find_table(only_plane, min_left=50) is None  # nothing would be left above it
