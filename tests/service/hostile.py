"""The hostile inputs of issue 15 as wire bodies, with the 4xx each must get: clouds of many
separate clusters or of wide ones, values beyond the workspace, a binary array of an absurd
shape. Used by the HTTP/Zenoh tests and the soak benchmark alike."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: The bearer token of the hostile-input test service.
TOKEN = "hostile-test-s3cret"
PUSH = {"start": [-0.3, 0.0, 0.02], "direction": [1.0, 0.0, 0.0]}


def cluster_cloud(count: int, points: int = 80, seed: int = 0) -> np.ndarray:
    """``count`` separate 4 cm clusters of ``points`` points each, 0.2 m apart on a grid of six
    columns on a table at z = 0 (metres, float32)."""
    rng = np.random.default_rng(seed)
    clusters = []
    for i in range(count):
        centre = np.array([(i % 6) * 0.2, (i // 6) * 0.2, 0.02])
        clusters.append(centre + rng.uniform(-0.02, 0.02, size=(points, 3)))
    return np.concatenate(clusters).astype(np.float32)


def wide_clusters(width: float, count: int, seed: int = 0) -> np.ndarray:
    """``count`` clusters of 3000 points, each ``width`` metres wide and 0.1 m tall, ``width``
    apart along x (metres, float32)."""
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(count):
        pts = rng.uniform(-width / 2, width / 2, size=(3000, 3))
        pts[:, 2] = rng.uniform(0.0, 0.1, 3000)
        pts[:, 0] += 2 * width * i
        parts.append(pts)
    return np.concatenate(parts).astype(np.float32)


def cluster_grid(count: int, width: float, seed: int = 0) -> np.ndarray:
    """``count`` separate clusters of 600 points, ``width`` metres wide and tall, 0.25 m apart
    on a grid of four columns on a table at z = 0 (metres, float32)."""
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(count):
        centre = np.array([(i % 4) * 0.25, (i // 4) * 0.25, width / 2])
        parts.append(centre + rng.uniform(-width / 2, width / 2, size=(600, 3)))
    return np.concatenate(parts).astype(np.float32)


def pile(count: int, half: float) -> list[dict[str, Any]]:
    """``count`` cubes of half-length ``half`` piled into each other (1 mm apart), on the table."""
    return [
        {
            "shape": {"size": [half] * 3, "exponents": [0.2, 0.2]},
            "pose": {"position": [0.001 * i, 0.0, half], "orientation": [0.0, 0.0, 0.0, 1.0]},
        }
        for i in range(count)
    ]


def far_object_predict(x: float) -> dict[str, Any]:
    """One 6 cm cube at ``x`` metres pushed outward (+x) from 0.1 m behind it."""
    cube = {
        "shape": {"size": [0.03, 0.03, 0.03], "exponents": [0.2, 0.2]},
        "pose": {"position": [x, 0.0, 0.03], "orientation": [0.0, 0.0, 0.0, 1.0]},
    }
    return {"objects": [cube], "push": {"start": [x - 0.1, 0.0, 0.03], "direction": [1, 0, 0]}}


@dataclass(frozen=True)
class Hostile:
    """One hostile request: its operation, body, and the status and (field, rule) it gets."""

    name: str
    operation: str
    body: dict[str, Any]
    status: int
    detail: tuple[str, str]


_HUGE_SHAPE = {"dtype": "float32", "shape": [0, 2**63], "data": b""}
HOSTILE = (
    Hostile("array_shape_0_2e63", "recognize", {"point_cloud": {"points": _HUGE_SHAPE}},
            400, ("point_cloud.points", "array_shape")),
    Hostile("cloud_at_3e38_m", "recognize",
            {"point_cloud": {"points": np.full((100, 3), 3e38, np.float32)}},
            422, ("point_cloud.points", "points_out_of_workspace")),
    Hostile("table_z_1e300", "predict", {**far_object_predict(0.0), "table_z": 1e300},
            422, ("table_z", "less_than_equal")),
    Hostile("object_at_999.95_pushed_out", "predict", far_object_predict(999.95),
            422, ("objects.0.pose.position.0", "position_out_of_workspace")),
    Hostile("24_clusters_recognize", "recognize", {"point_cloud": {"points": cluster_cloud(24)}},
            422, ("point_cloud.points", "too_many_segments")),
    Hostile("24_clusters_predict", "predict",
            {"point_cloud": {"points": cluster_cloud(24)}, "push": PUSH},
            422, ("point_cloud.points", "too_many_segments")),
    Hostile("0.55_m_clusters_predict", "predict",
            {"point_cloud": {"points": wide_clusters(0.55, 2)}, "push": PUSH},
            422, ("point_cloud.points", "objects_too_large")),
    Hostile("0.55_m_clusters_rollout", "rollout",
            {"point_cloud": {"points": wide_clusters(0.55, 2)}, "pushes": [PUSH, PUSH]},
            422, ("point_cloud.points", "objects_too_large")),
    Hostile("2_m_clusters_recognize", "recognize",
            {"point_cloud": {"points": wide_clusters(2.0, 1)}},
            422, ("point_cloud.points", "recognised_size_out_of_range")),
    Hostile("2_m_clusters_predict", "predict",
            {"point_cloud": {"points": wide_clusters(2.0, 2)}, "push": PUSH},
            422, ("point_cloud.points", "recognised_size_out_of_range")),
    Hostile("16_piled_objects_6_pushes", "rollout",
            {"objects": pile(16, 0.07), "pushes": [PUSH] * 6},
            422, ("pushes", "work_budget")),
    Hostile("16_piled_objects_32_pushes", "rollout",
            {"objects": pile(16, 0.05), "pushes": [PUSH] * 32},
            422, ("pushes", "work_budget")),
    Hostile("16_clusters_32_pushes", "rollout",
            {"point_cloud": {"points": cluster_grid(16, 0.12)}, "pushes": [PUSH] * 32},
            422, ("point_cloud.points", "work_budget")),
)  # fmt: skip
