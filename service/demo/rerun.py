"""``sqpd demo --rerun FILE.rrd``: the demo's scenes as a recording for the rerun viewer.

Needs the optional extra ``viz`` (``pip install 'sqpd[viz]'``, rerun-sdk). One timeline,
``scene``; at each scene the entity tree under ``world`` is cleared and logged anew:

- ``world/cloud_before``, ``world/cloud_after``: the camera points (metres), class id = label
  (0 table, i + 1 object i);
- ``world/push``: an arrow from the pusher's start along the 0.10 m push;
- ``world/<stage>/object_<i>``: the object's pose (translation in metres, quaternion x, y, z, w)
  and, below it, ``shape``: a mesh of its superquadric in its own frame. Stages: ``before``,
  ``predicted`` (without repulsion), ``repulsed`` (with repulsion), ``truth`` (the simulation).

World frame = robot base frame, z up. Open it with ``rerun FILE.rrd``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sqpd.client.schema import PUSH_DISTANCE
from sqpd.service.demo.scene import DemoScene, Poses

#: What to install for ``--rerun``.
VIZ_HINT = "pip install 'sqpd[viz]'"
#: RGBA colour of each stage's meshes.
STAGE_COLOURS: dict[str, tuple[int, int, int, int]] = {
    "before": (150, 150, 150, 120),
    "predicted": (255, 140, 0, 160),
    "repulsed": (30, 110, 230, 160),
    "truth": (40, 170, 60, 160),
}


class MissingExtraError(RuntimeError):
    """An optional extra the command needs is not installed."""


def require_rerun() -> None:
    """Fail early, before any work, when rerun-sdk is missing.

    Raises:
        MissingExtraError: naming the extra ``viz`` and how to install it.
    """
    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        raise MissingExtraError(
            f"--rerun needs rerun-sdk, the optional extra 'viz': {VIZ_HINT} ({exc})"
        ) from None


def _signed_power(value: NDArray[np.float64], exponent: float) -> NDArray[np.float64]:
    return np.sign(value) * np.abs(value) ** exponent


def superquadric_mesh(
    half_lengths: Sequence[float], exponents: Sequence[float], rings: int = 12, segments: int = 24
) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A triangle mesh of a superquadric surface in its own frame.

    ``x = a1 f(η, e1) f(ω, e2)``, ``y = a2 f(η, e1) g(ω, e2)``, ``z = a3 g(η, e1)`` with
    ``f(θ, e) = sgn(cos θ)|cos θ|^e``, ``g(θ, e) = sgn(sin θ)|sin θ|^e``, η in [-π/2, π/2]
    (``rings`` + 1 latitudes), ω in [0, 2π) (``segments`` longitudes).

    Returns:
        (V, 3) float32 vertices in metres and (T, 3) uint32 triangle vertex indices.
    """
    eta = np.linspace(-np.pi / 2.0, np.pi / 2.0, rings + 1)[:, None]
    omega = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)[None, :]
    e1, e2 = exponents
    grid = (rings + 1, segments)
    ring = np.broadcast_to(_signed_power(np.cos(eta), e1), grid)
    height = np.broadcast_to(_signed_power(np.sin(eta), e1), grid)
    vertices = np.stack(
        [half_lengths[0] * ring * _signed_power(np.cos(omega), e2),
         half_lengths[1] * ring * _signed_power(np.sin(omega), e2),
         half_lengths[2] * height],
        axis=-1,
    ).reshape(-1, 3)  # fmt: skip
    r, s = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = r * segments + s
    b = r * segments + (s + 1) % segments
    c, d = a + segments, b + segments
    triangles = np.concatenate(
        [np.stack([a, b, d], axis=-1).reshape(-1, 3), np.stack([a, d, c], axis=-1).reshape(-1, 3)]
    )
    return vertices.astype(np.float32), triangles.astype(np.uint32)


def write_recording(path: Path, scenes: Sequence[DemoScene]) -> None:
    """Write the predicted ``scenes`` to the rerun recording ``path`` (see the module doc).

    Raises:
        MissingExtraError: rerun-sdk is not installed.
        ValueError: a scene has no prediction.
    """
    require_rerun()
    import rerun as rr

    recording = rr.RecordingStream("sqpd_demo")
    recording.save(path)
    recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for scene in scenes:
        if scene.predicted is None or scene.repulsed is None:
            raise ValueError(f"scene {scene.index} has no prediction to record")
        recording.set_time("scene", sequence=scene.index)
        recording.log("world", rr.Clear(recursive=True))
        for name, cloud, labels in (
            ("cloud_before", scene.cloud_before, scene.labels_before),
            ("cloud_after", scene.cloud_after, scene.labels_after),
        ):
            keep = labels >= 0
            recording.log(f"world/{name}", rr.Points3D(cloud[keep], class_ids=labels[keep],
                                                       radii=0.001))  # fmt: skip
        recording.log(
            "world/push",
            rr.Arrows3D(origins=[scene.push_start], vectors=[PUSH_DISTANCE * scene.push_direction]),
        )
        stages: dict[str, Poses] = {"before": scene.before, "predicted": scene.predicted,
                                    "repulsed": scene.repulsed, "truth": scene.truth}  # fmt: skip
        for stage, poses in stages.items():
            for i in range(scene.num_objects):
                entity = f"world/{stage}/object_{i}"
                recording.log(entity, rr.Transform3D(
                    translation=poses.positions[i],
                    quaternion=rr.Quaternion(xyzw=poses.quaternions[i]),
                ))  # fmt: skip
                vertices, triangles = superquadric_mesh(scene.sizes[i], scene.exponents[i])
                recording.log(f"{entity}/shape", rr.Mesh3D(
                    vertex_positions=vertices, triangle_indices=triangles,
                    albedo_factor=STAGE_COLOURS[stage],
                ))  # fmt: skip
    recording.flush()
    recording.disconnect()
