"""The GT path as one object: objects → dynamics network → repulsion → penetration figures.

Used by the service and by the evaluation alike, so both measure the same thing. Frames: world
(robot base) frame, metres, quaternions (x, y, z, w); ``table_z`` is the table top's height.

:class:`RPipeline` is the recognition path in front of it: a scene cloud → segmentation →
recognition → the recognised objects → :class:`GTPipeline`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sqpd.models.geometry import EXPONENT_MAX, EXPONENT_MIN
from sqpd.models.nets.dynamics import DynamicsModel
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.penetration import PenetrationReport, measure_penetration
from sqpd.models.poses import yaw_from_quaternion
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import LearnedSegmenter, Segmenter, SubsampledSegmenter, renumber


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


def overlapping_before(scene: SceneBatch, repulsion: RepulsionConfig | None = None) -> Tensor:
    """(B,) bool: objects of the scene already penetrate each other deeper than repulsion's
    tolerance (5 mm by default), measured on its voxels.

    True objects resting on a table never do, so on recognised objects before a push this
    flags a segmentation or recognition failure (the thesis's §4.5.2 symptom).
    """
    config = repulsion or RepulsionConfig()
    report = measure_penetration(scene, config.voxel_size, config.distance)
    return report.scene_max_depth() > config.tolerance


class RPipeline:
    """Scene clouds → recognised superquadrics → (via :class:`GTPipeline`) predicted poses.

    ``recognize`` segments each cloud (a :mod:`~sqpd.models.segmenters` segmenter; a bare
    segmentation network means its arg-max labels), keeps the segments with at least
    ``min_points`` points, resamples each kept object's points to ``recognition_points`` (a
    generator seeded with ``seed`` on every call, so the answer is reproducible) and recognises
    one superquadric per object. The objects are then stood upright on the table, as the GT
    path assumes: only the **yaw** of the recognised quaternion is kept (roll and pitch are
    dropped, sizes are not permuted between axes) and the centre's height is set to
    ``z = table_z + a3`` (the object rests on the table); x and y are the recognised ones.

    Args:
        segmentation: the segmenter, or a segmentation network (arg-max).
        recognition: the recognition network.
        gt: the GT pipeline run on the recognised scene (its behaviour is unchanged); None for
            recognition only (``predict`` then raises).
        min_points: drop segmented objects with fewer points.
        recognition_points: points per object fed to the recognition network.
        seed: seed of the resampling.
        segmentation_points: clouds with more points are segmented on a seeded subsample of
            this many, every point then taking its nearest subsampled point's label (the
            networks were trained on 2048 points and their neighbour search is quadratic).
    """

    def __init__(
        self,
        segmentation: SegmentationNetwork | Segmenter,
        recognition: RecognitionNetwork,
        gt: GTPipeline | None,
        min_points: int = 50,
        recognition_points: int = 512,
        seed: int = 0,
        segmentation_points: int = 2048,
    ) -> None:
        if min_points < 1 or recognition_points < 1 or segmentation_points < 1:
            raise ValueError("min_points, recognition_points and segmentation_points must be >= 1")
        self.segmentation_points = segmentation_points
        if isinstance(segmentation, SegmentationNetwork):
            segmentation = LearnedSegmenter(segmentation)
        self.segmenter: Segmenter = segmentation
        self.recognition = recognition.eval()
        self.gt = gt
        self.min_points = min_points
        self.recognition_points = recognition_points
        self.seed = seed

    def recognize(
        self, clouds: Tensor, table_z: Tensor | float, mask: Tensor | None = None
    ) -> SceneBatch:
        """Recognise the objects of B scene clouds (see :meth:`recognize_with_counts`)."""
        return self.recognize_with_counts(clouds, table_z, mask)[0]

    def recognize_with_counts(
        self,
        clouds: Tensor,
        table_z: Tensor | float,
        mask: Tensor | None = None,
        segmenter: Segmenter | None = None,
    ) -> tuple[SceneBatch, Tensor]:
        """Recognise the objects of B scene clouds, and count each object's points.

        Args:
            clouds: (B, P, 3) scene points, world frame, metres, table points removed.
            table_z: (B,) or one table-top height, metres.
            mask: optional (B, P) bool, True for real points (padding is ignored).
            segmenter: this call's segmenter instead of the pipeline's.

        Returns:
            A float64 :class:`SceneBatch` of (B, S) slots (S = the most objects kept in one
            scene, at least 1), the recognised objects first, by decreasing point count, the
            rest masked out (padded with a 1 cm sphere-like placeholder at the origin), and
            (B, S) long, the points segmented to each kept object (0 for padding). Objects are
            upright (yaw only) and rest on the table (see the class docstring).
        """
        if clouds.ndim != 3 or clouds.shape[-1] != 3:
            raise ValueError(f"clouds must have shape (B, P, 3), got {tuple(clouds.shape)}")
        b, p = clouds.shape[:2]
        if mask is None:
            mask = torch.ones(b, p, dtype=torch.bool, device=clouds.device)
        elif mask.shape != (b, p) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape ({b}, {p})")
        table = torch.as_tensor(table_z, dtype=torch.float64).cpu().reshape(-1).expand(b)
        chosen = SubsampledSegmenter(segmenter or self.segmenter, self.segmentation_points)
        labels = chosen(clouds, mask).cpu()
        labels = renumber(labels, self.min_points)
        labels = labels.masked_fill(~mask.cpu(), -1)
        k = max(1, int(labels.max()) + 1)
        cpu_clouds = clouds.detach().to("cpu", torch.float32)
        generator = torch.Generator().manual_seed(self.seed)
        objects: list[Tensor] = []
        where: list[tuple[int, int]] = []
        counts = torch.zeros(b, k, dtype=torch.long)
        for scene in range(b):
            for slot in range(int(labels[scene].max()) + 1):
                points = cpu_clouds[scene][labels[scene] == slot]
                n = len(points)
                order = torch.randperm(n, generator=generator)
                take = order[torch.arange(self.recognition_points) % n]
                objects.append(points[take])
                where.append((scene, slot))
                counts[scene, slot] = n
        sizes = torch.full((b, k, 3), 0.01, dtype=torch.float64)
        exponents = torch.ones(b, k, 2, dtype=torch.float64)
        positions = torch.zeros(b, k, 3, dtype=torch.float64)
        quaternions = torch.zeros(b, k, 4, dtype=torch.float64)
        quaternions[..., 3] = 1.0
        scene_mask = torch.zeros(b, k, dtype=torch.bool)
        if objects:
            rec_device = next(self.recognition.parameters()).device
            with torch.no_grad():
                out = self.recognition(torch.stack(objects).to(rec_device))
            rows = torch.tensor([w[0] for w in where])
            cols = torch.tensor([w[1] for w in where])
            size = out.size.double().cpu()
            yaw = yaw_from_quaternion(out.quaternion.double().cpu())
            upright = torch.zeros(len(objects), 4, dtype=torch.float64)
            upright[:, 2], upright[:, 3] = torch.sin(yaw / 2), torch.cos(yaw / 2)
            position = out.position.double().cpu().clone()
            position[:, 2] = table[rows] + size[:, 2]
            sizes[rows, cols] = size
            exponents[rows, cols] = out.exponents.double().cpu().clamp(EXPONENT_MIN, EXPONENT_MAX)
            positions[rows, cols] = position
            quaternions[rows, cols] = upright
            scene_mask[rows, cols] = True
        return SceneBatch(sizes, exponents, positions, quaternions, scene_mask), counts

    def predict(
        self,
        clouds: Tensor,
        push_start: Tensor,
        push_direction: Tensor,
        table_z: Tensor | float,
        use_repulsion: bool = True,
        mask: Tensor | None = None,
    ) -> GTPrediction:
        """Recognise B scenes (:meth:`recognize`), then one push each via the GT pipeline.

        Args:
            clouds: (B, P, 3) scene points, world frame, metres (table removed).
            push_start: (B, 3) pusher start, metres. push_direction: (B, 3) direction.
            table_z: (B,) or one table-top height, metres.
            use_repulsion: run the repulsion module on the network's prediction.
            mask: optional (B, P) bool of the real points.

        Raises:
            ValueError: no object was recognised in any of the B scenes (a scene without
                objects is fine as long as another scene of the batch has one).
        """
        scene = self.recognize(clouds, table_z, mask)
        if not bool(scene.mask.any()):
            raise ValueError(
                f"no object recognised in any scene (each object needs >= {self.min_points} "
                "segmented points)"
            )
        if self.gt is None:
            raise ValueError("this RPipeline was built without a GT pipeline (no dynamics)")
        return self.gt.predict(scene, push_start, push_direction, table_z, use_repulsion)
