"""The GT path as one object: objects → dynamics network → repulsion → penetration figures.

Used by the service and by the evaluation alike, so both measure the same thing. Frames: world
(robot base) frame, metres, quaternions (x, y, z, w); ``table_z`` is the table top's height.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.nets.dynamics import DynamicsModel
from sqpd.models.penetration import PenetrationReport, measure_penetration
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch


@dataclass(frozen=True)
class GTPrediction:
    """One GT-path step for B scenes.

    Attributes:
        before: the input scenes.
        predicted: the network's after-push poses (same objects).
        repulsed: ``predicted`` after repulsion, or None when repulsion was off.
        repulsion: the repulsion's iterations, convergence and displacements, or None.
        penetration_predicted: penetration of ``predicted``.
        penetration_repulsed: penetration of ``repulsed``, or None.
    """

    before: SceneBatch
    predicted: SceneBatch
    repulsed: SceneBatch | None
    repulsion: RepulsionResult | None
    penetration_predicted: PenetrationReport
    penetration_repulsed: PenetrationReport | None

    @property
    def final(self) -> SceneBatch:
        """The answer: repulsed poses when repulsion ran, else the network's."""
        return self.repulsed if self.repulsed is not None else self.predicted


class GTPipeline:
    """Ground-truth objects and a push → predicted poses, with and without repulsion.

    Args:
        dynamics: the dynamics model (network + frame adapter).
        repulsion: repulsion settings (with the learned β).
        measure_voxel: voxel edge (m) of the reported penetration figures; defaults to the
            repulsion's own voxel size.
    """

    def __init__(
        self,
        dynamics: DynamicsModel,
        repulsion: RepulsionConfig | None = None,
        measure_voxel: float | None = None,
    ) -> None:
        self.dynamics = dynamics.eval()
        self.repulsion = repulsion or RepulsionConfig()
        self.measure_voxel = measure_voxel or self.repulsion.voxel_size

    def _measure(self, scene: SceneBatch) -> PenetrationReport:
        return measure_penetration(scene, self.measure_voxel, self.repulsion.distance)

    def predict(
        self,
        scene: SceneBatch,
        push_start: Tensor,
        push_direction: Tensor,
        table_z: Tensor | float,
        use_repulsion: bool = True,
    ) -> GTPrediction:
        """One push for each of B scenes.

        Args:
            scene: B scenes, world frame.
            push_start: (B, 3) pusher start, metres. push_direction: (B, 3) direction; its
                horizontal part is used. The push travels the trained 0.10 m.
            table_z: (B,) or one table-top height, metres.
            use_repulsion: run the repulsion module on the network's prediction.
        """
        table = torch.as_tensor(table_z, dtype=scene.dtype).expand(scene.num_scenes)
        positions, quaternions = self.dynamics.predict(scene, push_start, push_direction, table)
        predicted = scene.with_poses(positions.to(scene.dtype), quaternions.to(scene.dtype))
        if not use_repulsion:
            return GTPrediction(scene, predicted, None, None, self._measure(predicted), None)
        result = repulse(predicted, self.repulsion)
        repulsed = scene.with_poses(result.positions, result.quaternions)
        return GTPrediction(
            scene, predicted, repulsed, result, self._measure(predicted), self._measure(repulsed)
        )

    def rollout(
        self,
        scene: SceneBatch,
        push_starts: Sequence[Tensor],
        push_directions: Sequence[Tensor],
        table_z: Tensor | float,
        use_repulsion: bool = True,
    ) -> list[GTPrediction]:
        """K pushes in a row, each prediction fed into the next (thesis §5.2.2).

        Args:
            push_starts, push_directions: K tensors of shape (B, 3) each.
        """
        if len(push_starts) != len(push_directions):
            raise ValueError(
                f"push_starts and push_directions differ in length: {len(push_starts)} "
                f"vs {len(push_directions)}"
            )
        steps: list[GTPrediction] = []
        current = scene
        for start, direction in zip(push_starts, push_directions, strict=True):
            step = self.predict(current, start, direction, table_z, use_repulsion)
            steps.append(step)
            current = step.final
        return steps
