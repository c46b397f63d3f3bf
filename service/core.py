"""The model core: the loaded models and the batched operations the service answers.

Every operation takes a batch of validated wire requests and returns one result per request (a
response model, or an exception for that request alone); the micro-batcher calls it from its
single worker thread. Frames and units: the requests' frame (robot base), metres, radians,
quaternions (x, y, z, w).

- ``repulse`` runs :func:`sqpd.models.repulsion.repulse` once on one :class:`SceneBatch` holding
  every request of the batch (padded to the largest object count) and measures penetration before
  and after with :func:`sqpd.models.penetration.measure_penetration`.
- ``predict``, ``rollout`` (GT path) need a :class:`DynamicsModel`; the R path and ``recognize``
  need a :class:`RecognitionModel`. A core built without them is a real state of the service (no
  checkpoints found): those operations raise :class:`ModelNotLoaded` (HTTP 503 naming the model).
  With the models present, the core composes them: recognition → dynamics → repulsion →
  penetration, batched the same way as ``repulse``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor

from sqpd import __version__
from sqpd.client.schema import (
    MAX_OBJECTS,
    PUSH_DISTANCE,
    ModelInfo,
    PenetrationStats,
    Pose,
    PredictedObject,
    PredictedPenetration,
    PredictRequest,
    PredictResponse,
    RecognizedObject,
    RecognizeRequest,
    RecognizeResponse,
    RepulsedObject,
    RepulsedPenetration,
    RepulseRequest,
    RepulseResponse,
    RepulsionInfo,
    RolloutRequest,
    RolloutResponse,
    RolloutStep,
    SceneObject,
    Shape,
    Timing,
)
from sqpd.models.penetration import measure_penetration
from sqpd.models.pipeline import overlapping_before
from sqpd.models.repulsion import RepulsionConfig, RepulsionResult, repulse
from sqpd.models.scene import SceneBatch

log = logging.getLogger(__name__)

DTYPE = torch.float32
_NO_TIMING = Timing(queue=0.0, compute=0.0)


class ModelNotLoaded(RuntimeError):  # noqa: N818 - the name the API documents
    """An operation needs a model the service has not loaded (HTTP 503).

    Attributes:
        model: the missing model's name ("dynamics", "recognition").
        operation: the operation asked for.
        reason: why it is missing (e.g. no checkpoint in the models folder).
    """

    def __init__(self, model: str, operation: str, reason: str) -> None:
        super().__init__(f"'{operation}' needs the {model} model, which is not loaded: {reason}")
        self.model = model
        self.operation = operation
        self.reason = reason


class DynamicsModel(Protocol):
    """What the pipeline provides for the push prediction (SQPD-Net dynamics).

    Attributes:
        info: its entry in ``/v1/models`` (name "dynamics", loaded=True, version, ...).
    """

    info: ModelInfo

    def predict(
        self, scene: SceneBatch, push_start: Tensor, push_direction: Tensor, table_z: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The objects' poses after a push of ``PUSH_DISTANCE`` (0.10 m), without repulsion.

        Args:
            scene: B scenes of up to N objects (float32), request frame: metres, quaternions
                (x, y, z, w); ``mask`` marks real objects.
            push_start: (B, 3) pusher start, metres.
            push_direction: (B, 3) unit push direction in the table plane (z = 0).
            table_z: (B,) table-top height, metres.

        Returns:
            positions (B, N, 3) metres and quaternions (B, N, 4) (x, y, z, w) after the push;
            padded entries are ignored.
        """
        ...

    def warm_up(self) -> None:
        """Run once on a small input so that the first request is not slow."""
        ...


@dataclass(frozen=True)
class RecognizedScene:
    """The objects found in one point cloud (K objects), request frame.

    Attributes:
        sizes: (K, 3) half-lengths, metres. exponents: (K, 2).
        positions: (K, 3) metres. quaternions: (K, 4) (x, y, z, w).
        num_points: (K,) points of the cloud assigned to each object.
    """

    sizes: Tensor
    exponents: Tensor
    positions: Tensor
    quaternions: Tensor
    num_points: Tensor


class RecognitionModel(Protocol):
    """What the pipeline provides for the R path (segmentation + superquadric recognition).

    Attributes:
        infos: its entries in ``/v1/models`` (e.g. "segmentation" and "recognition").
    """

    infos: list[ModelInfo]

    def recognize(
        self, clouds: Sequence[Tensor], table_z: Tensor, segmenter: str
    ) -> list[RecognizedScene]:
        """Objects in each cloud.

        Args:
            clouds: B clouds, each (P_b, 3) float32 metres in the request frame.
            table_z: (B,) table-top height, metres.
            segmenter: one of ``sqpd.client.schema.SEGMENTERS``.

        Returns:
            One :class:`RecognizedScene` per cloud, at most ``MAX_OBJECTS`` objects each.
        """
        ...

    def warm_up(self) -> None:
        """Run once on a small input."""
        ...


def repulsion_config(settings: Any) -> RepulsionConfig:
    """A :class:`RepulsionConfig` from the service's ``RepulsionSettings``."""
    return RepulsionConfig(
        voxel_size=settings.voxel_size,
        step_weight=settings.step_weight,
        balance=settings.balance,
        tolerance=settings.tolerance,
        max_iterations=settings.max_iterations,
        max_translation_step=settings.max_translation_step,
        max_rotation_step=settings.max_rotation_step,
        distance=settings.distance,
    )


# -------------------------------------------------------------------------- scene packing


@dataclass(frozen=True)
class _Scenes:
    """Objects of several requests as one padded batch, plus the counts."""

    batch: SceneBatch
    counts: list[int]


def _pack(scenes: Sequence[Sequence[SceneObject]]) -> _Scenes:
    """One float32 :class:`SceneBatch` for ``scenes`` (lists of wire objects), padded."""
    b = len(scenes)
    n = max(1, *(len(s) for s in scenes)) if scenes else 1
    sizes = np.full((b, n, 3), 0.01, dtype=np.float32)
    exps = np.full((b, n, 2), 1.0, dtype=np.float32)
    positions = np.zeros((b, n, 3), dtype=np.float32)
    quats = np.zeros((b, n, 4), dtype=np.float32)
    quats[..., 3] = 1.0
    mask = np.zeros((b, n), dtype=bool)
    for s, objects in enumerate(scenes):
        for i, obj in enumerate(objects):
            sizes[s, i] = obj.shape.size
            exps[s, i] = obj.shape.exponents
            positions[s, i] = obj.pose.position
            quats[s, i] = obj.pose.orientation
            mask[s, i] = True
    batch = SceneBatch(
        torch.from_numpy(sizes),
        torch.from_numpy(exps),
        torch.from_numpy(positions),
        torch.from_numpy(quats),
        torch.from_numpy(mask),
    )
    return _Scenes(batch, [len(s) for s in scenes])


def _pose(position: Sequence[float], quaternion: Sequence[float]) -> Pose:
    return Pose(
        position=(float(position[0]), float(position[1]), float(position[2])),
        orientation=(
            float(quaternion[0]),
            float(quaternion[1]),
            float(quaternion[2]),
            float(quaternion[3]),
        ),
    )


def _stats(ratio: float, depth: float) -> PenetrationStats:
    return PenetrationStats(ratio=min(100.0, max(0.0, 100.0 * ratio)), max_depth=max(0.0, depth))


def _shapes(batch: SceneBatch, counts: Sequence[int]) -> list[list[Shape]]:
    sizes, exps = batch.sizes.tolist(), batch.exponents.tolist()
    return [
        [Shape(size=tuple(sizes[s][i]), exponents=tuple(exps[s][i])) for i in range(c)]
        for s, c in enumerate(counts)
    ]


def _poses(positions: Tensor, quaternions: Tensor, counts: Sequence[int]) -> list[list[Pose]]:
    q = torch.nn.functional.normalize(quaternions.detach(), dim=-1)
    p, ql = positions.detach().tolist(), q.tolist()
    return [[_pose(p[s][i], ql[s][i]) for i in range(c)] for s, c in enumerate(counts)]


@dataclass(frozen=True)
class _StepResult:
    """One batched step: per scene the answer objects, the repulsion info, the objects at their
    final poses (the input of a next rollout step) and whether they overlapped before."""

    answers: list[list[PredictedObject]]
    infos: list[RepulsionInfo | None]
    finals: list[list[SceneObject]]
    overlapping: list[bool]


class ModelCore:
    """The loaded models and the batched operations.

    Args:
        repulsion: the repulsion module's settings.
        measure_voxel_size: voxel edge of the reported penetration ratio and depth, metres.
        table_z: table-top height for requests that omit it, metres.
        dynamics: the dynamics network, or None (predict/rollout answer ModelNotLoaded).
        recognition: segmentation + recognition, or None (recognize and the R path answer
            ModelNotLoaded).
        missing: why each absent model is absent (model name → reason), for errors and
            ``/v1/models``.
        segmenter: the R path's segmenter for requests that name none.
    """

    def __init__(
        self,
        repulsion: RepulsionConfig | None = None,
        *,
        measure_voxel_size: float = 0.005,
        table_z: float = 0.0,
        dynamics: DynamicsModel | None = None,
        recognition: RecognitionModel | None = None,
        missing: dict[str, str] | None = None,
        segmenter: str = "euclidean",
    ) -> None:
        self.repulsion_config = repulsion or RepulsionConfig()
        self.segmenter = segmenter
        self.measure_voxel_size = measure_voxel_size
        self.table_z = table_z
        self.dynamics = dynamics
        self.recognition = recognition
        self.missing = dict(missing or {})
        self.warmed = False

    @classmethod
    def load(
        cls,
        models_dir: Path | None,
        repulsion: RepulsionConfig | None = None,
        *,
        measure_voxel_size: float = 0.005,
        table_z: float = 0.0,
        segmenter: str = "euclidean",
    ) -> ModelCore:
        """The core with whatever models ``models_dir`` (or the bundled folder) provides.

        A ``dynamics`` checkpoint enables predict and rollout (GT path); a ``repulsion``
        checkpoint supplies the learned β; ``segmentation`` and ``recognition`` checkpoints
        enable recognize and the R path.
        """
        from sqpd.service.loading import find_models

        dynamics, recognition, config, missing = find_models(
            models_dir, repulsion or RepulsionConfig()
        )
        return cls(
            config,
            measure_voxel_size=measure_voxel_size,
            table_z=table_z,
            dynamics=dynamics,
            recognition=recognition,
            missing=missing,
            segmenter=segmenter,
        )

    # --------------------------------------------------------------------------- info

    @property
    def versions(self) -> dict[str, str]:
        out = {"repulsion": __version__}
        if self.dynamics is not None:
            out["dynamics"] = self.dynamics.info.version or "unknown"
        if self.recognition is not None:
            for info in self.recognition.infos:
                out[info.name] = info.version or "unknown"
        return out

    def model_infos(self) -> list[ModelInfo]:
        """Entries of ``/v1/models``: every model, loaded or not."""
        cfg = self.repulsion_config
        infos = [
            ModelInfo(
                name="repulsion",
                loaded=True,
                version=__version__,
                architecture="gradient descent on the voxel penetration potential (thesis "
                "§3.2, Algorithm 1); no trained weights but beta",
                metrics={
                    "voxel_size_m": cfg.voxel_size,
                    "tolerance_m": cfg.tolerance,
                    "max_iterations": float(cfg.max_iterations),
                    "balance": cfg.balance,
                },
                input_shapes={
                    "sizes": ["B", "N", 3],
                    "exponents": ["B", "N", 2],
                    "positions": ["B", "N", 3],
                    "quaternions": ["B", "N", 4],
                },
                output_shapes={"positions": ["B", "N", 3], "quaternions": ["B", "N", 4]},
            )
        ]
        if self.dynamics is not None:
            infos.append(self.dynamics.info)
        else:
            infos.append(
                ModelInfo(name="dynamics", loaded=False, detail=self.missing.get("dynamics"))
            )
        if self.recognition is not None:
            infos.extend(self.recognition.infos)
        else:
            infos.append(
                ModelInfo(name="recognition", loaded=False, detail=self.missing.get("recognition"))
            )
        return infos

    def _need_dynamics(self, operation: str) -> DynamicsModel:
        if self.dynamics is None:
            raise ModelNotLoaded(
                "dynamics", operation, self.missing.get("dynamics", "no checkpoint")
            )
        return self.dynamics

    def _need_recognition(self, operation: str) -> RecognitionModel:
        if self.recognition is None:
            raise ModelNotLoaded(
                "recognition", operation, self.missing.get("recognition", "no checkpoint")
            )
        return self.recognition

    # ---------------------------------------------------------------------- lifecycle

    def warm_up(self) -> None:
        """Run every loaded model once on a small scene (first-call costs paid here)."""
        obj = SceneObject.model_validate(
            {"shape": {"size": [0.03, 0.03, 0.03], "exponents": [0.2, 0.2]},
             "pose": {"position": [0.0, 0.0, 0.03], "orientation": [0, 0, 0, 1]}}
        )  # fmt: skip
        other = obj.model_copy(
            update={"pose": Pose(position=(0.05, 0.0, 0.03), orientation=(0, 0, 0, 1))}
        )
        self.repulse([RepulseRequest(objects=[obj, other])])
        if self.dynamics is not None:
            self.dynamics.warm_up()
        if self.recognition is not None:
            self.recognition.warm_up()
        self.warmed = True

    def run(self, operation: str, requests: Sequence[Any]) -> Sequence[Any]:
        """The batcher's handler: dispatch one operation group."""
        # No inference_mode here: repulsion descends a gradient (autograd inside).
        if operation == "repulse":
            return self.repulse(requests)
        if operation == "predict":
            return self.predict(requests)
        if operation == "recognize":
            return self.recognize(requests)
        if operation == "rollout":
            return self.rollout(requests)
        raise ValueError(f"unknown operation {operation!r}")

    # ------------------------------------------------------------------------ repulse

    def _repulse(self, batch: SceneBatch) -> RepulsionResult:
        return repulse(batch, self.repulsion_config)

    def _penetration(self, batch: SceneBatch) -> tuple[list[list[float]], list[list[float]]]:
        report = measure_penetration(batch, self.measure_voxel_size)
        ratio: list[list[float]] = report.ratio.tolist()
        depth: list[list[float]] = report.max_depth.tolist()
        return ratio, depth

    def _before_after(
        self, batch: SceneBatch, result: RepulsionResult, subset: Tensor | None = None
    ) -> tuple[list[list[float]], list[list[float]], list[list[float]], list[list[float]]]:
        """Per-object penetration before and after repulsion, in one measurement call.

        ``result`` is the repulsion of ``batch`` (or of ``batch.select(subset)``). Returns the
        figures of every scene of ``batch`` before, and of the repulsed scenes after: the ones
        repulsion moved are measured again, the others keep their values.
        """
        rows = torch.arange(batch.num_scenes) if subset is None else subset
        repulsed = batch.select(rows).with_poses(result.positions, result.quaternions)
        moved = (result.displacement != 0).any(-1).any(-1).nonzero().flatten()
        after = repulsed.select(moved)
        both = SceneBatch.cat([batch, after])
        ratio, depth = self._penetration(both)
        b = batch.num_scenes
        ratio0, depth0 = ratio[:b], depth[:b]
        ratio1 = [ratio0[s] for s in rows.tolist()]
        depth1 = [depth0[s] for s in rows.tolist()]
        for k, s in enumerate(moved.tolist()):
            ratio1[s], depth1[s] = ratio[b + k], depth[b + k]
        return ratio0, depth0, ratio1, depth1

    def repulse(self, requests: Sequence[RepulseRequest]) -> list[RepulseResponse]:
        """Repulsion of every request's scene in one call (one padded SceneBatch)."""
        packed = _pack([r.objects for r in requests])
        batch = packed.batch
        result = self._repulse(batch)
        ratio0, depth0, ratio1, depth1 = self._before_after(batch, result)
        poses = _poses(result.positions, result.quaternions, packed.counts)
        iterations, converged = result.iterations.tolist(), result.converged.tolist()
        versions = self.versions
        responses = []
        for s, request in enumerate(requests):
            objects = [
                RepulsedObject(
                    shape=obj.shape,
                    pose_before=obj.pose,
                    pose_repulsed=poses[s][i],
                    penetration=RepulsedPenetration(
                        before=_stats(ratio0[s][i], depth0[s][i]),
                        repulsed=_stats(ratio1[s][i], depth1[s][i]),
                    ),
                )
                for i, obj in enumerate(request.objects)
            ]
            responses.append(
                RepulseResponse(
                    objects=objects,
                    repulsion=RepulsionInfo(
                        iterations=int(iterations[s]), converged=bool(converged[s])
                    ),
                    models=versions,
                    timing_ms=_NO_TIMING,
                )
            )
        return responses

    # ------------------------------------------------------------- predict, recognize

    def _recognize_scenes(
        self,
        operation: str,
        clouds: Sequence[np.ndarray[Any, Any]],
        table_z: Sequence[float],
        segmenters: Sequence[str | None],
    ) -> list[RecognizedScene]:
        """Recognise each cloud, one model call per segmenter asked for (None: the default)."""
        model = self._need_recognition(operation)
        names = [self.segmenter if s is None else s for s in segmenters]
        scenes: list[RecognizedScene | None] = [None] * len(clouds)
        for name in dict.fromkeys(names):
            index = [i for i, n in enumerate(names) if n == name]
            tensors = [torch.as_tensor(np.array(clouds[i], dtype=np.float32)) for i in index]
            table = torch.tensor([table_z[i] for i in index], dtype=DTYPE)
            with torch.no_grad():
                found = model.recognize(tensors, table, name)
            if len(found) != len(index):
                raise RuntimeError(f"recognition returned {len(found)} scenes for {len(index)}")
            for i, scene in zip(index, found, strict=True):
                scenes[i] = scene
        return [s for s in scenes if s is not None]

    def recognize(self, requests: Sequence[RecognizeRequest]) -> list[RecognizeResponse]:
        """Objects found in each request's point cloud (one recognition call)."""
        table = [self.table_z if r.table_z is None else r.table_z for r in requests]
        scenes = self._recognize_scenes(
            "recognize",
            [r.point_cloud.points for r in requests],
            table,
            [r.segmentation for r in requests],
        )
        versions = self.versions
        return [
            RecognizeResponse(
                objects=[
                    RecognizedObject(shape=obj.shape, pose=obj.pose, num_points=count)
                    for obj, count in zip(
                        _scene_objects(scene), scene.num_points.tolist(), strict=True
                    )
                ],
                models=versions,
                timing_ms=_NO_TIMING,
            )
            for scene in scenes
        ]

    def _initial_objects(
        self, operation: str, requests: Sequence[PredictRequest | RolloutRequest]
    ) -> list[list[SceneObject] | BaseException]:
        """Each request's objects: given (GT path) or recognised (R path)."""
        out: list[list[SceneObject] | BaseException] = [
            list(r.objects) if r.objects is not None else [] for r in requests
        ]
        cloud_index = [i for i, r in enumerate(requests) if r.point_cloud is not None]
        if cloud_index:
            try:
                scenes = self._recognize_scenes(
                    operation,
                    [requests[i].point_cloud.points for i in cloud_index],  # type: ignore[union-attr]
                    [self._table(requests[i]) for i in cloud_index],
                    [requests[i].segmentation for i in cloud_index],
                )
                for i, scene in zip(cloud_index, scenes, strict=True):
                    out[i] = _scene_objects(scene)
            except ModelNotLoaded as exc:
                for i in cloud_index:
                    out[i] = exc
        return out

    def _table(self, request: PredictRequest | RolloutRequest) -> float:
        return self.table_z if request.table_z is None else request.table_z

    def _step(
        self,
        scenes: Sequence[Sequence[SceneObject]],
        pushes: Sequence[Any],
        table_z: Sequence[float],
        repulsion: Sequence[bool],
        operation: str,
    ) -> _StepResult:
        """One push for each scene: dynamics → repulsion (where asked) → penetration."""
        dynamics = self._need_dynamics(operation)
        packed = _pack(scenes)
        batch = packed.batch
        overlapping: list[bool] = overlapping_before(batch, self.repulsion_config).tolist()
        start = torch.tensor([p.start for p in pushes], dtype=DTYPE)
        direction = torch.tensor([p.direction for p in pushes], dtype=DTYPE)
        with torch.no_grad():
            positions, quaternions = dynamics.predict(
                batch, start, direction, torch.tensor(table_z, dtype=DTYPE)
            )
        predicted = batch.with_poses(positions.to(DTYPE), quaternions.to(DTYPE))
        predicted_poses = _poses(predicted.positions, predicted.quaternions, packed.counts)
        want = [s for s, flag in enumerate(repulsion) if flag]
        repulsed_poses: dict[int, list[Pose]] = {}
        infos: list[RepulsionInfo | None] = [None] * len(scenes)
        ratio_r: dict[int, list[float]] = {}
        depth_r: dict[int, list[float]] = {}
        if not want:
            ratio_p, depth_p = self._penetration(predicted)
        else:
            index = torch.tensor(want, dtype=torch.long)
            sub = predicted.select(index)
            result = self._repulse(sub)
            # One measurement for the predicted scenes and the repulsed ones that moved.
            ratio_p, depth_p, r_ratio, r_depth = self._before_after(predicted, result, index)
            sub_poses = _poses(
                result.positions, result.quaternions, [packed.counts[s] for s in want]
            )
            for k, s in enumerate(want):
                repulsed_poses[s] = sub_poses[k]
                ratio_r[s], depth_r[s] = r_ratio[k], r_depth[k]
                infos[s] = RepulsionInfo(
                    iterations=int(result.iterations[k]), converged=bool(result.converged[k])
                )
        answers: list[list[PredictedObject]] = []
        finals: list[list[SceneObject]] = []
        for s, objects in enumerate(scenes):
            row, final = [], []
            for i, obj in enumerate(objects):
                rep = repulsed_poses.get(s)
                row.append(
                    PredictedObject(
                        shape=obj.shape,
                        pose_before=obj.pose,
                        pose_predicted=predicted_poses[s][i],
                        pose_repulsed=None if rep is None else rep[i],
                        penetration=PredictedPenetration(
                            predicted=_stats(ratio_p[s][i], depth_p[s][i]),
                            repulsed=None if rep is None else _stats(ratio_r[s][i], depth_r[s][i]),
                        ),
                    )
                )
                final.append(
                    SceneObject(
                        shape=obj.shape, pose=predicted_poses[s][i] if rep is None else rep[i]
                    )
                )
            answers.append(row)
            finals.append(final)
        return _StepResult(answers, infos, finals, overlapping)

    def predict(self, requests: Sequence[PredictRequest]) -> list[PredictResponse | BaseException]:
        """One push per request: (recognition →) dynamics → repulsion, batched."""
        self._need_dynamics("predict")
        initial = self._initial_objects("predict", requests)
        ok = [i for i, o in enumerate(initial) if not isinstance(o, BaseException)]
        out: list[Any] = [o if isinstance(o, BaseException) else _PENDING for o in initial]
        if ok:
            scenes = [initial[i] for i in ok]
            step = self._step(
                scenes,  # type: ignore[arg-type]
                [requests[i].push for i in ok],
                [self._table(requests[i]) for i in ok],
                [requests[i].repulsion for i in ok],
                "predict",
            )
            versions = self.versions
            for k, i in enumerate(ok):
                out[i] = PredictResponse(
                    objects=step.answers[k],
                    repulsion=step.infos[k],
                    overlapping_before=step.overlapping[k],
                    models=versions,
                    timing_ms=_NO_TIMING,
                )
        return out

    def rollout(self, requests: Sequence[RolloutRequest]) -> list[RolloutResponse | BaseException]:
        """Chained pushes (thesis §5.2.2): step k of every request in one batched call."""
        self._need_dynamics("rollout")
        initial = self._initial_objects("rollout", requests)
        out: list[Any] = [o if isinstance(o, BaseException) else _PENDING for o in initial]
        ok = [i for i, o in enumerate(initial) if not isinstance(o, BaseException)]
        current: dict[int, list[SceneObject]] = {i: initial[i] for i in ok}  # type: ignore[misc]
        steps: dict[int, list[RolloutStep]] = {i: [] for i in ok}
        longest = max((len(requests[i].pushes) for i in ok), default=0)
        overlapping: dict[int, bool] = {}
        for k in range(longest):
            active = [i for i in ok if len(requests[i].pushes) > k]
            step = self._step(
                [current[i] for i in active],
                [requests[i].pushes[k] for i in active],
                [self._table(requests[i]) for i in active],
                [requests[i].repulsion for i in active],
                "rollout",
            )
            for j, i in enumerate(active):
                steps[i].append(
                    RolloutStep(
                        push=requests[i].pushes[k], objects=step.answers[j], repulsion=step.infos[j]
                    )
                )
                current[i] = step.finals[j]
                overlapping.setdefault(i, step.overlapping[j])
        versions = self.versions
        for i in ok:
            out[i] = RolloutResponse(
                steps=steps[i],
                overlapping_before=overlapping[i],
                models=versions,
                timing_ms=_NO_TIMING,
            )
        result: list[RolloutResponse | BaseException] = out
        return result


_PENDING: Any = object()


def _scene_objects(scene: RecognizedScene) -> list[SceneObject]:
    k = int(scene.sizes.shape[0])
    if k > MAX_OBJECTS:
        raise RuntimeError(f"recognition found {k} objects, more than {MAX_OBJECTS}")
    sizes, exps = scene.sizes.tolist(), scene.exponents.tolist()
    poses = _poses(scene.positions[None], scene.quaternions[None], [k])[0]
    return [
        SceneObject(shape=Shape(size=tuple(sizes[i]), exponents=tuple(exps[i])), pose=poses[i])
        for i in range(k)
    ]


__all__ = [
    "PUSH_DISTANCE",
    "DynamicsModel",
    "ModelCore",
    "ModelNotLoaded",
    "RecognitionModel",
    "RecognizedScene",
    "repulsion_config",
]
