"""One scene of ``sqpd demo`` as plain numpy arrays: shapes, poses at every stage, push, clouds.

The stages are the poses before the push, the service's prediction without and with repulsion,
and the simulated truth after the push. World frame = robot base frame (z up); metres,
quaternions scalar-last (x, y, z, w). No torch: the figures and the rerun recording read these.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sqpd.client.schema import PredictResponse

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Poses:
    """The poses of a scene's objects.

    Attributes:
        positions: (n, 3) object centres, metres.
        quaternions: (n, 4) orientations (x, y, z, w).
    """

    positions: FloatArray
    quaternions: FloatArray


@dataclass(frozen=True)
class DemoScene:
    """One simulated push and what the service predicted for it.

    Attributes:
        index: the scene's number in the demo (0-based).
        sizes: (n, 3) superquadric half-lengths a1, a2, a3, metres (objects stand upright).
        exponents: (n, 2) superquadric exponents e1 (vertical), e2 (horizontal).
        before: the poses before the push.
        truth: the poses after the push in the MuJoCo simulation.
        push_start: (3,) where the pusher starts, metres.
        push_direction: (3,) unit push direction in the table plane.
        pushed: the index of the object the push aims at (its centre is on the push line).
        cloud_before: (P, 3) camera points before the push, metres.
        labels_before: (P,) point labels: 0 table, i + 1 object i, -1 none.
        cloud_after: (P, 3) camera points after the push, metres.
        labels_after: (P,) labels of ``cloud_after``.
        predicted: the dynamics network's poses (None until predicted).
        repulsed: the predicted poses after repulsion (None until predicted).
    """

    index: int
    sizes: FloatArray
    exponents: FloatArray
    before: Poses
    truth: Poses
    push_start: FloatArray
    push_direction: FloatArray
    pushed: int
    cloud_before: NDArray[np.float32]
    labels_before: NDArray[np.int8]
    cloud_after: NDArray[np.float32]
    labels_after: NDArray[np.int8]
    predicted: Poses | None = None
    repulsed: Poses | None = None

    @property
    def num_objects(self) -> int:
        return int(self.sizes.shape[0])

    def wire_objects(self) -> list[dict[str, Any]]:
        """The objects before the push as ``SceneObject`` dicts (the GT path's request)."""
        return [
            {
                "shape": {"size": self.sizes[i].tolist(), "exponents": self.exponents[i].tolist()},
                "pose": {
                    "position": self.before.positions[i].tolist(),
                    "orientation": self.before.quaternions[i].tolist(),
                },
            }
            for i in range(self.num_objects)
        ]

    def with_prediction(self, response: PredictResponse) -> DemoScene:
        """This scene with the predicted and repulsed poses of a ``predict`` answer.

        Raises:
            ValueError: the answer has another object count or no repulsed poses.
        """
        if len(response.objects) != self.num_objects:
            raise ValueError(
                f"scene {self.index}: {self.num_objects} objects sent, "
                f"{len(response.objects)} in the answer"
            )
        repulsed = [o.pose_repulsed for o in response.objects]
        if any(p is None for p in repulsed):
            raise ValueError(f"scene {self.index}: the answer has no repulsed poses")
        predicted = Poses(
            np.array([o.pose_predicted.position for o in response.objects]),
            np.array([o.pose_predicted.orientation for o in response.objects]),
        )
        after = Poses(
            np.array([p.position for p in repulsed if p is not None]),
            np.array([p.orientation for p in repulsed if p is not None]),
        )
        return replace(self, predicted=predicted, repulsed=after)


def scene_from_record(record: Mapping[str, NDArray[Any]], index: int) -> DemoScene:
    """A :class:`DemoScene` from one simulator record (``sqpd.client.sim.episode``)."""
    n = int(record["n_objects"])
    return DemoScene(
        index=index,
        sizes=np.asarray(record["sq_size"][:n], dtype=np.float64),
        exponents=np.asarray(record["sq_exponents"][:n], dtype=np.float64),
        before=Poses(
            np.asarray(record["positions_before"][:n], dtype=np.float64),
            np.asarray(record["quaternions_before"][:n], dtype=np.float64),
        ),
        truth=Poses(
            np.asarray(record["positions_after"][:n], dtype=np.float64),
            np.asarray(record["quaternions_after"][:n], dtype=np.float64),
        ),
        push_start=np.asarray(record["push_start"], dtype=np.float64),
        push_direction=np.asarray(record["push_direction"], dtype=np.float64),
        pushed=int(record["push_object"]),
        cloud_before=np.asarray(record["cloud_before"], dtype=np.float32),
        labels_before=np.asarray(record["labels_before"], dtype=np.int8),
        cloud_after=np.asarray(record["cloud_after"], dtype=np.float32),
        labels_after=np.asarray(record["labels_after"], dtype=np.int8),
    )
