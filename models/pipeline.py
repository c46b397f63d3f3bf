"""Every path of a request, in one place: recognition → dynamics → repulsion → measurement.

The service (:mod:`sqpd.service.core` only translates the wire to tensors and back) and the
evaluation (``sqpd eval``) both call these classes, so they compute and measure the same thing.
Frames: world (robot base) frame, metres, quaternions (x, y, z, w); ``table_z`` is the table
top's height.

- :class:`GTPipeline`: given objects → (dynamics network →) repulsion where asked → the
  penetration figures (:data:`~sqpd.models.measurement.MEASUREMENT`), for one push
  (:meth:`~GTPipeline.predict`), for chained pushes with ragged counts
  (:meth:`~GTPipeline.rollout`) and for repulsion alone (:meth:`~GTPipeline.repulse`).
- :class:`RPipeline`: scene clouds → segmentation → recognition → the recognised objects, then
  :class:`GTPipeline`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import torch
from torch import Tensor, nn

from sqpd.client.schema import EXPONENT_MAX, EXPONENT_MIN
from sqpd.models.deadline import Cancelled, Deadline, check
from sqpd.models.measurement import MEASUREMENT, PenetrationMeasure
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.penetration import PenetrationReport
from sqpd.models.poses import yaw_from_quaternion
from sqpd.models.prior import PRIOR_REACH
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.segmenters import LearnedSegmenter, Segmenter, SubsampledSegmenter, renumber


class PushDynamics(Protocol):
    """What predicts a push: :class:`sqpd.models.nets.dynamics.DynamicsModel`, or a test double."""

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        """(B, N, 3) positions and (B, N, 4) quaternions (x, y, z, w) after a 0.10 m push.

        Args:
            scene: B scenes of up to N objects. push_start: (B, 3) metres.
            push_direction: (B, 3); its horizontal part is used. table_z: (B,) metres.
        """
        ...


@dataclass(frozen=True)
class RepulsionStep:
    """Repulsion of B scenes and their penetration before and after.

    Attributes:
        before: the input scenes. repulsed: the same objects after repulsion.
        result: iterations, convergence and displacements.
        penetration_before, penetration_repulsed: per-object figures (:data:`MEASUREMENT`).
    """

    before: SceneBatch
    repulsed: SceneBatch
    result: RepulsionResult
    penetration_before: PenetrationReport
    penetration_repulsed: PenetrationReport


@dataclass(frozen=True)
class GTPrediction:
    """One push for B scenes.

    Attributes:
        before: the input scenes.
        predicted: the network's after-push poses (same objects).
        repulsed: ``predicted`` after repulsion for the scenes that asked for it (the others
            hold their predicted poses), or None when no scene asked.
        use_repulsion: (B,) bool, the scenes repulsion ran on.
        repulsion: the repulsion's result over all B scenes (zero displacement, 0 iterations and
            not converged where it did not run), or None.
        penetration_predicted: penetration of ``predicted``.
        penetration_repulsed: penetration of ``repulsed``, or None.
        overlapping_before: (B,) bool, see :func:`overlapping_before`; None unless asked for.
        scenes: (B,) long, which scenes of the caller's batch these are (a ragged rollout's
            later steps hold only the scenes with pushes left).
    """

    before: SceneBatch
    predicted: SceneBatch
    repulsed: SceneBatch | None
    use_repulsion: Tensor
    repulsion: RepulsionResult | None
    penetration_predicted: PenetrationReport
    penetration_repulsed: PenetrationReport | None
    overlapping_before: Tensor | None
    scenes: Tensor

    @property
    def final(self) -> SceneBatch:
        """The answer: repulsed poses where repulsion ran, else the network's."""
        return self.repulsed if self.repulsed is not None else self.predicted


#: Objects of a scene overlap "before the push" when some object penetrates another deeper than
#: this, metres: true objects resting on a table never do, recognised ones do when segmentation
#: or recognition failed (the thesis's §4.5.2 symptom).
OVERLAP_DEPTH = 0.005


def overlapping_before(scene: SceneBatch, measure: PenetrationMeasure = MEASUREMENT) -> Tensor:
    """(B,) bool: objects of the scene penetrate each other deeper than :data:`OVERLAP_DEPTH`."""
    return measure(scene).scene_max_depth() > OVERLAP_DEPTH


def _scatter_rows(base: Tensor, index: Tensor, rows: Tensor) -> Tensor:
    out = base.clone()
    out[index] = rows.to(base.dtype)
    return out


def _full_result(scene: SceneBatch, index: Tensor, part: RepulsionResult) -> RepulsionResult:
    """A repulsion result over all B scenes of ``scene`` from one over ``scene.select(index)``
    (``part`` itself where ``index`` holds every scene)."""
    b = scene.num_scenes
    if len(index) == b:
        return part
    depth = scene.sizes.new_zeros(b)
    return RepulsionResult(
        positions=_scatter_rows(scene.positions, index, part.positions),
        quaternions=_scatter_rows(scene.quaternions, index, part.quaternions),
        displacement=_scatter_rows(scene.positions.new_zeros(*scene.mask.shape, 3), index,
                                   part.displacement),
        iterations=_scatter_rows(torch.zeros(b, dtype=torch.long), index, part.iterations),
        converged=_scatter_rows(torch.zeros(b, dtype=torch.bool), index, part.converged),
        max_depth=_scatter_rows(depth, index, part.max_depth),
        initial_max_depth=_scatter_rows(depth, index, part.initial_max_depth),
    )  # fmt: skip


class GTPipeline:
    """Given objects and a push → predicted poses, with and without repulsion, and their
    penetration figures.

    Args:
        dynamics: the dynamics model (network + frame adapter), or None for repulsion only
            (:meth:`predict` and :meth:`rollout` then raise).
        repulsion: repulsion settings (with the learned β).
        measurement: how the reported penetration figures are measured.
    """

    def __init__(
        self,
        dynamics: PushDynamics | None,
        repulsion: RepulsionConfig | None = None,
        measurement: PenetrationMeasure = MEASUREMENT,
    ) -> None:
        module: object = dynamics
        if isinstance(module, nn.Module):
            module.eval()
        self.dynamics = dynamics
        self.repulsion = repulsion or RepulsionConfig()
        self.measurement = measurement

    def measure_before_after(
        self, before: SceneBatch, after: SceneBatch, extra: SceneBatch | None = None
    ) -> tuple[PenetrationReport, PenetrationReport, PenetrationReport | None]:
        """Penetration of ``before``, of ``after`` (the same B scenes at other poses) and of
        ``extra`` scenes in one measurement call: only the scenes of ``after`` whose poses
        differ from ``before`` are measured again."""
        moved = ((after.positions != before.positions).any(-1)
                 | (after.quaternions != before.quaternions).any(-1)).any(-1)  # fmt: skip
        index = moved.nonzero().flatten()
        changed = after if len(index) == after.num_scenes else after.select(index)
        parts = [before, changed] + ([] if extra is None else [extra])
        every = self.measurement(SceneBatch.cat(parts))
        b, n, m = before.num_scenes, before.max_objects, len(index)
        ratio, depth = every.ratio[:b, :n], every.max_depth[:b, :n]
        first = PenetrationReport(ratio=ratio, max_depth=depth)
        second = PenetrationReport(
            ratio=_scatter_rows(ratio, index, every.ratio[b : b + m, :n]),
            max_depth=_scatter_rows(depth, index, every.max_depth[b : b + m, :n]),
        )
        third = None
        if extra is not None:
            k = extra.max_objects
            third = PenetrationReport(every.ratio[b + m :, :k], every.max_depth[b + m :, :k])
        return first, second, third

    def repulse(
        self, scene: SceneBatch, tolerance: Tensor | None = None, deadline: Deadline | None = None
    ) -> RepulsionStep:
        """Repulsion of B scenes, with their penetration before and after; ``tolerance`` (B,)
        metres per scene, or None for the repulsion's setting. ``deadline``: the callers'
        (:mod:`sqpd.models.deadline`), checked between the stages; past it :class:`Cancelled`
        is raised."""
        result = repulse(scene, self.repulsion, tolerance=tolerance, deadline=deadline)
        check(deadline, "the measurement")
        repulsed = scene.with_poses(result.positions, result.quaternions)
        before, after, _ = self.measure_before_after(scene, repulsed)
        return RepulsionStep(scene, repulsed, result, before, after)

    def predict(
        self,
        scene: SceneBatch,
        push_start: Tensor,
        push_direction: Tensor,
        table_z: Tensor | float,
        use_repulsion: bool | Tensor = True,
        check_overlap: bool = False,
        tolerance: Tensor | None = None,
        deadline: Deadline | None = None,
    ) -> GTPrediction:
        """One push for each of B scenes.

        Args:
            scene: B scenes, world frame.
            push_start: (B, 3) pusher start, metres. push_direction: (B, 3) direction; its
                horizontal part is used. The push travels the trained 0.10 m.
            table_z: (B,) or one table-top height, metres.
            use_repulsion: run the repulsion module on the network's prediction: for every
                scene, or (B,) bool per scene.
            check_overlap: also report :func:`overlapping_before` of the input (measured in
                the same call as the predicted and repulsed scenes).
            tolerance: (B,) the repulsion's tolerance per scene, metres (None: its setting).
            deadline: the callers' deadline (:mod:`sqpd.models.deadline`), checked between
                the dynamics, the repulsion's iterations and the measurement.

        Raises:
            Cancelled: every scene's deadline passed (or its flag was set) before the end.
        """
        if self.dynamics is None:
            raise ValueError("this GTPipeline has no dynamics model (repulsion only)")
        check(deadline, "the dynamics")
        b, dtype = scene.num_scenes, scene.dtype
        table = torch.as_tensor(table_z, dtype=dtype).reshape(-1).expand(b)
        with torch.no_grad():
            positions, quaternions = self.dynamics.predict(
                scene, push_start.to(dtype), push_direction.to(dtype), table
            )
        predicted = scene.with_poses(positions.to(dtype), quaternions.to(dtype))
        flags = torch.as_tensor(use_repulsion, dtype=torch.bool).reshape(-1).expand(b)
        result, repulsed = None, None
        if bool(flags.any()):
            index = flags.nonzero().flatten()
            part = predicted.select(index) if len(index) < b else predicted
            wanted = None if tolerance is None else tolerance[index]
            mine = None if deadline is None else deadline.select(index)
            part_result = repulse(part, self.repulsion, tolerance=wanted, deadline=mine)
            result = _full_result(predicted, index, part_result)
            repulsed = predicted.with_poses(result.positions, result.quaternions)
        check(deadline, "the measurement")
        pen_predicted, pen_repulsed, pen_input = self.measure_before_after(
            predicted, predicted if repulsed is None else repulsed, scene if check_overlap else None
        )
        overlap = None if pen_input is None else pen_input.scene_max_depth() > OVERLAP_DEPTH
        return GTPrediction(
            scene, predicted, repulsed, flags, result, pen_predicted,
            None if repulsed is None else pen_repulsed, overlap, torch.arange(b),
        )  # fmt: skip

    def rollout(
        self,
        scene: SceneBatch,
        push_starts: Sequence[Tensor],
        push_directions: Sequence[Tensor],
        table_z: Tensor | float,
        use_repulsion: bool | Tensor = True,
        push_counts: Tensor | None = None,
        check_overlap: bool = False,
        tolerance: Tensor | None = None,
        deadline: Deadline | None = None,
    ) -> list[GTPrediction]:
        """K pushes in a row, each prediction fed into the next (thesis §5.2.2).

        Args:
            push_starts, push_directions: K tensors of shape (B, 3) each.
            table_z: (B,) or one table-top height, metres.
            use_repulsion: for every scene, or (B,) bool.
            push_counts: (B,) long, how many of the K pushes each scene takes (default: all).
                Step k holds only the scenes with more than k pushes; its ``scenes`` says which.
            check_overlap: report :func:`overlapping_before` of the input in step 0.
            tolerance: (B,) the repulsion's tolerance per scene, metres (None: its setting).
            deadline: the callers' deadline (:mod:`sqpd.models.deadline`): a scene past it
                drops out before its next push, and a push stopped at the deadline
                (:meth:`predict`) ends the rollout of its scenes; such a scene's steps end
                before its push count (the caller compares), never with a partial push.
        """
        if len(push_starts) != len(push_directions):
            raise ValueError(
                f"push_starts and push_directions differ in length: {len(push_starts)} "
                f"vs {len(push_directions)}"
            )
        b = scene.num_scenes
        counts = torch.full((b,), len(push_starts)) if push_counts is None else push_counts
        if counts.shape != (b,) or bool((counts > len(push_starts)).any()):
            raise ValueError(f"push_counts must be (B,) = ({b},) values of at most K")
        table = torch.as_tensor(table_z, dtype=scene.dtype).reshape(-1).expand(b)
        flags = torch.as_tensor(use_repulsion, dtype=torch.bool).reshape(-1).expand(b)
        steps: list[GTPrediction] = []
        active = torch.arange(b)
        current = scene
        for k, (start, direction) in enumerate(zip(push_starts, push_directions, strict=True)):
            keep = counts[active] > k
            if deadline is not None:
                keep &= deadline.select(active).alive()
            if not bool(keep.any()):
                break
            if not bool(keep.all()):
                active, current = active[keep], current.select(keep)
            try:
                step = self.predict(
                    current, start[active], direction[active], table[active], flags[active],
                    check_overlap=check_overlap and k == 0,
                    tolerance=None if tolerance is None else tolerance[active],
                    deadline=None if deadline is None else deadline.select(active),
                )  # fmt: skip
            except Cancelled:
                break  # every scene of this push is past its deadline: their rollouts end
            steps.append(replace(step, scenes=active))
            current = step.final
        return steps


def pad_clouds(clouds: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    """B clouds of P_b points each → (B, P, 3) padded with zeros and the (B, P) bool mask of the
    real points (P = the largest P_b)."""
    longest = max([1, *(len(c) for c in clouds)])
    dtype = clouds[0].dtype if clouds else torch.float32
    batch = torch.zeros(len(clouds), longest, 3, dtype=dtype)
    mask = torch.zeros(len(clouds), longest, dtype=torch.bool)
    for b, cloud in enumerate(clouds):
        batch[b, : len(cloud)] = cloud
        mask[b, : len(cloud)] = True
    return batch, mask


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
            scene, at least 1), the recognised objects first, by decreasing point count, and
            (B, S) long, the points segmented to each kept object (0 for padding). Objects are
            upright (yaw only) and rest on the table (see the class docstring).
        """
        labels = self.segment(clouds, mask, segmenter)
        return self.recognize_segments(clouds, labels, table_z)

    def segment(
        self, clouds: Tensor, mask: Tensor | None = None, segmenter: Segmenter | None = None
    ) -> Tensor:
        """The first half of :meth:`recognize_with_counts`: each point's object.

        Args:
            clouds: (B, P, 3) scene points, world frame, metres.
            mask: optional (B, P) bool, True for real points.
            segmenter: this call's segmenter instead of the pipeline's.

        Returns:
            (B, P) long CPU labels: 0..k-1 for the k kept segments of a scene (those with at
            least ``min_points`` points, by decreasing size), -1 for dropped points and padding.
            ``labels.max(-1).values + 1`` is each scene's object count.
        """
        if clouds.ndim != 3 or clouds.shape[-1] != 3:
            raise ValueError(f"clouds must have shape (B, P, 3), got {tuple(clouds.shape)}")
        b, p = clouds.shape[:2]
        if mask is None:
            mask = torch.ones(b, p, dtype=torch.bool, device=clouds.device)
        elif mask.shape != (b, p) or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape ({b}, {p})")
        chosen = SubsampledSegmenter(segmenter or self.segmenter, self.segmentation_points)
        labels = renumber(chosen(clouds, mask).cpu(), self.min_points)
        return labels.masked_fill(~mask.cpu(), -1)

    def recognize_segments(
        self, clouds: Tensor, labels: Tensor, table_z: Tensor | float
    ) -> tuple[SceneBatch, Tensor]:
        """The second half of :meth:`recognize_with_counts`: one superquadric per segment of
        :meth:`segment`'s ``labels`` ((B, P) long), for (B, P, 3) ``clouds`` (metres) on tables
        at ``table_z`` ((B,) or one height, metres). Returns what
        :meth:`recognize_with_counts` returns."""
        b = clouds.shape[0]
        table = torch.as_tensor(table_z, dtype=torch.float64).cpu().reshape(-1).expand(b)
        per_scene = (labels.max(-1).values + 1).clamp(min=0).tolist()
        cpu_clouds = clouds.detach().to("cpu", torch.float32)
        generator = torch.Generator().manual_seed(self.seed)
        samples: list[Tensor] = []
        counts = torch.zeros(b, max([1, *per_scene]), dtype=torch.long)
        for scene, k in enumerate(per_scene):
            for slot in range(k):
                points = cpu_clouds[scene][labels[scene] == slot]
                n = len(points)
                order = torch.randperm(n, generator=generator)
                samples.append(points[order[torch.arange(self.recognition_points) % n]])
                counts[scene, slot] = n
        objects = self._recognise(samples, per_scene, table)
        return SceneBatch.from_list(objects, max_objects=counts.shape[1]), counts

    def recognize_with_prior(
        self,
        clouds: Tensor,
        table_z: Tensor | float,
        prior: SceneBatch,
        mask: Tensor | None = None,
        reach: float = PRIOR_REACH,
        segmenter: Segmenter | None = None,
    ) -> tuple[SceneBatch, Tensor]:
        """Recognise B scene clouds with a prior: the objects predicted for them (e.g. the
        last push's answer), whose identities the result keeps.

        The cloud is segmented (the pipeline's segmenter, or ``segmenter``) and each point
        claimed by the prior object whose surface is nearest, within ``reach``; each prior
        object names the segment holding most of its claims, a segment two prior objects
        name is split along their claims (objects the segmenter merged), the other segments
        are new objects (:func:`~sqpd.models.prior.segment_with_prior`). Each object is then
        recognised from its points (the prior's shapes and poses are not copied). Objects
        with fewer than ``min_points`` points are dropped.

        Args:
            clouds, table_z, mask: as :meth:`recognize_with_counts`.
            prior: B scenes of the objects expected, world frame (any slots, padding masked).
            segmenter: segments the cloud (the pipeline's when None).

        Returns:
            The recognised scene (as :meth:`recognize`: upright, on the table; slots in the
            prior's order, new objects after them) and (B, S) long identities: the prior slot
            each recognised object continues, −1 for a new object or padding.
        """
        from sqpd.models.prior import recognize_with_prior

        return recognize_with_prior(self, clouds, table_z, prior, mask, reach, segmenter)

    def _recognise(
        self, samples: list[Tensor], per_scene: list[int], table: Tensor
    ) -> list[SceneObjects]:
        """Upright superquadrics for the (R, points, 3) ``samples``, split into scenes."""
        if not samples:
            none = torch.zeros(0, 4, dtype=torch.float64)
            return [SceneObjects(none[:, :3], none[:, :2], none[:, :3], none)] * len(per_scene)
        device = next(self.recognition.parameters()).device
        with torch.no_grad():
            out = self.recognition(torch.stack(samples).to(device))
        scene_of = torch.repeat_interleave(torch.arange(len(per_scene)), torch.tensor(per_scene))
        size = out.size.double().cpu()
        yaw = yaw_from_quaternion(out.quaternion.double().cpu())
        upright = torch.zeros(len(samples), 4, dtype=torch.float64)
        upright[:, 2], upright[:, 3] = torch.sin(yaw / 2), torch.cos(yaw / 2)
        position = out.position.double().cpu().clone()
        position[:, 2] = table[scene_of] + size[:, 2]
        exponents = out.exponents.double().cpu().clamp(EXPONENT_MIN, EXPONENT_MAX)
        parts = [torch.split(t, per_scene) for t in (size, exponents, position, upright)]
        return [SceneObjects(*part) for part in zip(*parts, strict=True)]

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
