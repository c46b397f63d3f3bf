"""The model core: the loaded models, and the wire ↔ tensor translation around the pipeline.

Every operation takes a batch of validated wire requests and returns one result per request (a
response model, or an exception for that request alone); the micro-batcher calls it from its
single worker thread. All computation is :mod:`sqpd.models.pipeline`'s (the same code ``sqpd
eval`` runs): this module packs the requests into one float32 :class:`SceneBatch`
(:meth:`SceneBatch.from_list`), calls :class:`GTPipeline` / :class:`RPipeline` once per batch, and
unpacks the tensors into response models. Frames and units: the requests' frame (robot base),
metres, radians, quaternions (x, y, z, w).

``predict`` and ``rollout`` need a dynamics model; the R path and ``recognize`` need the
segmentation and recognition networks. A core built without them is a real state of the service
(no checkpoints found): those operations raise :class:`ModelNotLoaded` (HTTP 503 naming it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd import __version__
from sqpd.client.schema import (
    COORDINATE_MAX,
    DEFAULT_SEGMENTER,
    MAX_OBJECTS,
    MIN_NORM,
    SEGMENTERS,
    ModelInfo,
    PenetrationStats,
    Pose,
    PredictedObject,
    PredictedPenetration,
    PredictRequest,
    PredictResponse,
    Push,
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
from sqpd.models.deadline import Cancelled, Deadline
from sqpd.models.measurement import MEASUREMENT, PenetrationMeasure
from sqpd.models.nets.recognition import RecognitionNetwork
from sqpd.models.nets.segmentation import SegmentationNetwork
from sqpd.models.penetration import PenetrationReport
from sqpd.models.pipeline import GTPipeline, GTPrediction, PushDynamics, RPipeline
from sqpd.models.repulsion import RepulsionConfig
from sqpd.models.scene import PAD_EXPONENT, PAD_SIZE, SceneBatch, SceneObjects
from sqpd.models.segmenters import Segmenter, make_segmenter
from sqpd.service import budget
from sqpd.service.budget import DEFAULT_MAX_WORK
from sqpd.service.errors import RequestError, invalid
from sqpd.service.loading import find_models
from sqpd.service.r_path import CloudJob, Recognised, recognise
from sqpd.service.table_height import TableChoice, for_cloud, for_objects

log = logging.getLogger(__name__)

#: The service computes in float32 (the networks' dtype); ``sqpd eval`` in float64.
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


# ------------------------------------------------------------------ wire <-> tensors


def _scene_objects(objects: Sequence[SceneObject]) -> SceneObjects:
    """One scene's wire objects as (K, ·) float32 tensors."""
    rows = [(*o.shape.size, *o.shape.exponents, *o.pose.position, *o.pose.orientation)
            for o in objects]  # fmt: skip
    flat = torch.tensor(rows, dtype=DTYPE).reshape(len(objects), 12)
    return SceneObjects(flat[:, :3], flat[:, 3:5], flat[:, 5:8], flat[:, 8:])


def wire_scene(scenes: Sequence[Sequence[SceneObject]]) -> SceneBatch:
    """Wire scenes (lists of objects) as one padded float32 :class:`SceneBatch` (what
    :meth:`SceneBatch.from_list` makes of them, filled in one numpy table)."""
    counts = [len(objects) for objects in scenes]
    n = max([1, *counts])
    table = np.zeros((len(scenes), n, 12), dtype=np.float32)
    table[..., :3], table[..., 3:5], table[..., 11] = PAD_SIZE, PAD_EXPONENT, 1.0
    for s, objects in enumerate(scenes):
        if objects:
            table[s, : len(objects)] = [
                (*o.shape.size, *o.shape.exponents, *o.pose.position, *o.pose.orientation)
                for o in objects
            ]
    t = torch.from_numpy(table)
    mask = torch.from_numpy(np.arange(n) < np.array(counts, dtype=np.int64)[:, None])
    return SceneBatch(t[..., :3], t[..., 3:5], t[..., 5:8], t[..., 8:], mask)


def _host(value: Tensor) -> NDArray[np.float64]:
    """A small tensor as a float64 numpy array: the answers' few values are converted and
    checked in numpy, where each operation costs a fraction of a torch operation's overhead."""
    return value.detach().to("cpu", torch.float64).numpy()


def _wire_poses(positions: Tensor, quaternions: Tensor, counts: Sequence[int]) -> list[list[Pose]]:
    """(B, N, 3) and (B, N, 4) tensors → the first ``counts[b]`` poses of each scene.

    Values no answer may hold (non-finite, beyond ±COORDINATE_MAX, a zero quaternion) are
    replaced so that conversion never fails; :func:`_out_of_range` finds the scenes holding
    them, whose answers are refused instead."""
    bound = COORDINATE_MAX
    position, quat = _host(positions), _host(quaternions)
    with np.errstate(all="ignore"):
        norm = np.sqrt(np.square(quat).sum(-1, keepdims=True))
        # NaN fails both comparisons: one test for the usual case, where nothing is replaced.
        clean = bool(
            (np.abs(position) <= bound).all() and ((norm >= MIN_NORM) & (norm < np.inf)).all()
        )
    if not clean:
        position = np.nan_to_num(position, nan=0.0, posinf=bound, neginf=-bound).clip(-bound, bound)
        quat = np.nan_to_num(quat, nan=0.0, posinf=0.0, neginf=0.0)
        norm = np.sqrt(np.square(quat).sum(-1, keepdims=True))
        small = norm < MIN_NORM  # replaced by the identity, whose norm is 1
        quat, norm = (
            np.where(small, np.array([0.0, 0.0, 0.0, 1.0]), quat),
            np.where(small, 1.0, norm),
        )
    p, q = position.tolist(), (quat / norm).tolist()
    return [
        [Pose(position=tuple(p[s][i]), orientation=tuple(q[s][i])) for i in range(c)]
        for s, c in enumerate(counts)
    ]


def _wire_objects(scene: SceneBatch) -> list[list[SceneObject]]:
    """The real objects of each scene as wire objects (recognised scenes: objects first)."""
    counts = scene.counts.tolist()
    sizes, exponents = scene.sizes.tolist(), scene.exponents.tolist()
    poses = _wire_poses(scene.positions, scene.quaternions, counts)
    return [
        [
            SceneObject(
                shape=Shape(size=tuple(sizes[s][i]), exponents=tuple(exponents[s][i])),
                pose=poses[s][i],
            )
            for i in range(c)
        ]
        for s, c in enumerate(counts)
    ]


def _wire_stats(report: PenetrationReport, counts: Sequence[int]) -> list[list[PenetrationStats]]:
    ratio, depth = report.ratio.tolist(), report.max_depth.tolist()
    return [
        [
            PenetrationStats(
                ratio=min(100.0, max(0.0, 100.0 * ratio[s][i])),
                max_depth=depth[s][i] if math.isfinite(depth[s][i]) and depth[s][i] > 0 else 0.0,
            )
            for i in range(c)
        ]
        for s, c in enumerate(counts)
    ]


def _out_of_range(*scenes: SceneBatch | None) -> list[bool]:
    """Per scene: a real object of the scene has a pose in one of ``scenes`` that no answer
    may hold (non-finite, beyond ±COORDINATE_MAX, a zero quaternion)."""
    bad: NDArray[np.bool_] | None = None
    for scene in scenes:
        if scene is None:
            continue
        pos, quat = _host(scene.positions), _host(scene.quaternions)
        with np.errstate(invalid="ignore", over="ignore"):
            wrong = (~np.isfinite(pos) | (np.abs(pos) > COORDINATE_MAX)).any(-1)
            wrong |= ~np.isfinite(quat).all(-1) | (np.sqrt(np.square(quat).sum(-1)) < MIN_NORM)
        per_scene = (wrong & scene.mask.numpy()).any(-1)
        bad = per_scene if bad is None else bad | per_scene
    assert bad is not None
    return [bool(v) for v in bad]


def _prediction_out_of_range(field: str) -> RequestError:
    return invalid(
        field, "prediction_out_of_range",
        f"the predicted poses leave the answer's range (finite, within ±{COORDINATE_MAX:g} m)",
    )  # fmt: skip


def _push_tensors(pushes: Sequence[Push]) -> tuple[Tensor, Tensor]:
    start = torch.tensor([p.start for p in pushes], dtype=DTYPE).reshape(-1, 3)
    direction = torch.tensor([p.direction for p in pushes], dtype=DTYPE).reshape(-1, 3)
    return start, direction


def _predicted_objects(
    step: GTPrediction,
    before: Sequence[Sequence[SceneObject]],
    identities: Sequence[Sequence[int]],
) -> tuple[list[list[PredictedObject]], list[RepulsionInfo | None]]:
    """The answer objects and repulsion info of each scene of one pipeline step.

    ``before`` gives each scene's objects as the answer echoes them (shape, pose before),
    ``identities`` their identities (:class:`~sqpd.service.r_path.Recognised`)."""
    counts = [len(objects) for objects in before]
    predicted = _wire_poses(step.predicted.positions, step.predicted.quaternions, counts)
    pen_predicted = _wire_stats(step.penetration_predicted, counts)
    flags = step.use_repulsion.tolist()
    repulsed: list[list[Pose]] | None = None
    pen_repulsed: list[list[PenetrationStats]] | None = None
    infos: list[RepulsionInfo | None] = [None] * len(counts)
    if step.repulsed is not None and step.penetration_repulsed is not None:
        repulsed = _wire_poses(step.repulsed.positions, step.repulsed.quaternions, counts)
        pen_repulsed = _wire_stats(step.penetration_repulsed, counts)
    if step.repulsion is not None:
        iterations, converged = step.repulsion.iterations.tolist(), step.repulsion.converged
        for s, flag in enumerate(flags):
            if flag:
                infos[s] = RepulsionInfo(iterations=iterations[s], converged=bool(converged[s]))
    answers = []
    for s, objects in enumerate(before):
        rep = flags[s] and repulsed is not None and pen_repulsed is not None
        answers.append(
            [
                PredictedObject(
                    shape=obj.shape,
                    pose_before=obj.pose,
                    pose_predicted=predicted[s][i],
                    pose_repulsed=repulsed[s][i] if rep and repulsed is not None else None,
                    penetration=PredictedPenetration(
                        predicted=pen_predicted[s][i],
                        repulsed=pen_repulsed[s][i] if rep and pen_repulsed is not None else None,
                    ),
                    identity=identities[s][i],
                )
                for i, obj in enumerate(objects)
            ]
        )
    return answers, infos


class ModelCore:
    """The loaded models, the pipeline over them, and the batched operations.

    Args:
        repulsion: the repulsion module's settings.
        measurement: how the reported penetration figures are measured.
        table_z: table-top height for requests that omit it, metres; None: inferred per
            request (:mod:`sqpd.service.table_height`).
        dynamics: the dynamics model, or None (predict/rollout answer ModelNotLoaded).
        segmentation, recognition: the R path's networks, or None (recognize and the R path
            answer ModelNotLoaded).
        infos: the ``/v1/models`` entries of the loaded models.
        missing: why each absent model is absent (model name → reason).
        segmenter: the R path's segmenter for requests that name none.
        max_objects: most segments a request's cloud may split into (422 beyond, before
            recognition).
        max_work: the work budget (:mod:`sqpd.service.budget`) of an R-path request, checked
            on its recognised objects before the dynamics run.
    """

    def __init__(
        self,
        repulsion: RepulsionConfig | None = None,
        *,
        measurement: PenetrationMeasure = MEASUREMENT,
        table_z: float | None = None,
        dynamics: PushDynamics | None = None,
        segmentation: SegmentationNetwork | None = None,
        recognition: RecognitionNetwork | None = None,
        infos: Sequence[ModelInfo] = (),
        missing: Mapping[str, str] | None = None,
        segmenter: str = DEFAULT_SEGMENTER,
        max_objects: int = MAX_OBJECTS,
        max_work: float = DEFAULT_MAX_WORK,
    ) -> None:
        self.max_objects = max_objects
        self.max_work = max_work
        self.repulsion_config = repulsion or RepulsionConfig()
        self.gt = GTPipeline(dynamics, self.repulsion_config, measurement)
        self.r: RPipeline | None = None
        self.segmenters: dict[str, Segmenter] = {}
        if segmentation is not None and recognition is not None:
            self.r = RPipeline(segmentation, recognition, self.gt)
            self.segmenters = {name: make_segmenter(name, segmentation) for name in SEGMENTERS}
        self.segmenter = segmenter
        self.table_z = table_z
        self.infos = list(infos)
        self.missing = dict(missing or {})
        self.warmed = False

    @classmethod
    def load(
        cls,
        models_dir: Path | None,
        repulsion: RepulsionConfig | None = None,
        *,
        measurement: PenetrationMeasure = MEASUREMENT,
        table_z: float | None = None,
        segmenter: str = DEFAULT_SEGMENTER,
        max_objects: int = MAX_OBJECTS,
        max_work: float = DEFAULT_MAX_WORK,
    ) -> ModelCore:
        """The core with whatever models ``models_dir`` (or the bundled folder) provides
        (:func:`sqpd.service.loading.find_models`)."""
        found = find_models(models_dir, repulsion or RepulsionConfig())
        return cls(
            found.repulsion,
            measurement=measurement,
            table_z=table_z,
            dynamics=found.dynamics,
            segmentation=found.segmentation,
            recognition=found.recognition,
            infos=found.infos,
            missing=found.missing,
            segmenter=segmenter,
            max_objects=max_objects,
            max_work=max_work,
        )

    # --------------------------------------------------------------------------- info

    @property
    def versions(self) -> dict[str, str]:
        out = {"repulsion": __version__}
        for info in self.infos:
            out[info.name] = info.version or "unknown"
        return out

    def model_infos(self) -> list[ModelInfo]:
        """Entries of ``/v1/models``: every model, loaded or not."""
        cfg, measure = self.repulsion_config, self.gt.measurement
        out = [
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
                    "measurement_voxel_size_m": measure.voxel_size,
                },
                input_shapes={
                    "sizes": ["B", "N", 3],
                    "exponents": ["B", "N", 2],
                    "positions": ["B", "N", 3],
                    "quaternions": ["B", "N", 4],
                },
                output_shapes={"positions": ["B", "N", 3], "quaternions": ["B", "N", 4]},
            ),
            *self.infos,
        ]
        names = {info.name for info in out}
        for name in ("dynamics", "recognition"):
            if name in self.missing and name not in names:
                out.append(ModelInfo(name=name, loaded=False, detail=self.missing[name]))
        return out

    def _need_dynamics(self, operation: str) -> None:
        if self.gt.dynamics is None:
            raise ModelNotLoaded(
                "dynamics", operation, self.missing.get("dynamics", "no checkpoint")
            )

    def _need_recognition(self, operation: str) -> RPipeline:
        if self.r is None:
            raise ModelNotLoaded(
                "recognition", operation, self.missing.get("recognition", "no checkpoint")
            )
        return self.r

    # ---------------------------------------------------------------------- lifecycle

    def warm_up(self) -> None:
        """Run every loaded model once on a small scene (first-call costs paid here)."""
        cube = SceneObjects(
            torch.full((2, 3), 0.03), torch.full((2, 2), 0.2),
            torch.tensor([[0.0, 0.0, 0.03], [0.05, 0.0, 0.03]]),
            torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2),
        )  # fmt: skip
        scene = SceneBatch.from_list([cube], dtype=DTYPE)
        self.gt.repulse(scene)
        if self.gt.dynamics is not None:
            push = torch.tensor([[-0.1, 0.0, 0.03]]), torch.tensor([[1.0, 0.0, 0.0]])
            self.gt.predict(scene, *push, 0.0, check_overlap=True)
        if self.r is not None:
            cloud = torch.rand(1, 256, 3, generator=torch.Generator().manual_seed(0)) * 0.1
            self.r.recognize_with_counts(cloud, 0.0, segmenter=self.segmenters["refined"])
        self.warmed = True

    def run(
        self, operation: str, requests: Sequence[Any], deadline: Deadline | None = None
    ) -> Sequence[Any]:
        """The batcher's handler: dispatch one operation group. Every refusal is returned in
        its request's place (a missing model for all of them), never raised for the group.

        ``deadline`` (one instant per request, :mod:`sqpd.models.deadline`) stops the work
        between steps once its callers have given up: a request cut so gets
        :class:`~sqpd.models.deadline.Cancelled` in its place."""
        # No inference_mode here: repulsion descends a gradient (autograd inside).
        handlers: dict[str, Callable[[Sequence[Any], Deadline | None], Sequence[Any]]] = {
            "repulse": self.repulse, "predict": self.predict,
            "recognize": self.recognize, "rollout": self.rollout,
        }  # fmt: skip
        if operation not in handlers:
            raise ValueError(f"unknown operation {operation!r}")
        try:
            return handlers[operation](requests, deadline)
        except (ModelNotLoaded, Cancelled) as exc:
            return [exc] * len(requests)

    # ------------------------------------------------------------------------ repulse

    def repulse(
        self, requests: Sequence[RepulseRequest], deadline: Deadline | None = None
    ) -> list[RepulseResponse]:
        """Repulsion of every request's scene in one pipeline call (one padded SceneBatch)."""
        scene = wire_scene([r.objects for r in requests])
        step = self.gt.repulse(scene, self._tolerance(requests), deadline)
        counts = [len(r.objects) for r in requests]
        poses = _wire_poses(step.repulsed.positions, step.repulsed.quaternions, counts)
        before = _wire_stats(step.penetration_before, counts)
        after = _wire_stats(step.penetration_repulsed, counts)
        iterations, converged = step.result.iterations.tolist(), step.result.converged.tolist()
        versions = self.versions
        return [
            RepulseResponse(
                objects=[
                    RepulsedObject(
                        shape=obj.shape,
                        pose_before=obj.pose,
                        pose_repulsed=poses[s][i],
                        penetration=RepulsedPenetration(before=before[s][i], repulsed=after[s][i]),
                    )
                    for i, obj in enumerate(request.objects)
                ],
                repulsion=RepulsionInfo(iterations=iterations[s], converged=bool(converged[s])),
                models=versions,
                timing_ms=_NO_TIMING,
            )
            for s, request in enumerate(requests)
        ]

    # ------------------------------------------------------------- predict, recognize

    def _tolerance(
        self, requests: Sequence[PredictRequest | RolloutRequest | RepulseRequest]
    ) -> Tensor:
        """(B,) each request's repulsion tolerance, metres (the setting where it names none)."""
        default = self.repulsion_config.tolerance
        values = [default if r.tolerance is None else r.tolerance for r in requests]
        return torch.tensor(values, dtype=DTYPE)

    def _table(self, request: PredictRequest | RolloutRequest | RecognizeRequest) -> TableChoice:
        """The request's table height, its warnings and (R path) its cloud without the table."""
        given = self.table_z if request.table_z is None else request.table_z
        if isinstance(request, RecognizeRequest) or request.objects is None:
            assert request.point_cloud is not None
            return for_cloud(request.point_cloud.cropped(), given)
        return for_objects(request.objects, given)

    def _recognize(
        self,
        operation: str,
        requests: Sequence[PredictRequest | RolloutRequest | RecognizeRequest],
        tables: Sequence[TableChoice],
        bound_volume: bool,
        deadline: Deadline | None = None,
    ) -> list[Recognised | RequestError]:
        """Each request's recognised scene (:func:`sqpd.service.r_path.recognise`) or its 422,
        in request order, from its cloud and table (:meth:`_table`)."""
        r_path = self._need_recognition(operation)
        jobs = [
            CloudJob(
                _cloud(table),
                table.table_z,
                self.segmenter if r.segmentation is None else r.segmentation,
                None if r.prior is None else _scene_objects(r.prior),
            )
            for r, table in zip(requests, tables, strict=True)
        ]
        return recognise(
            r_path, self.segmenters, jobs, max_objects=self.max_objects,
            bound_volume=bound_volume, deadline=deadline,
        )  # fmt: skip

    def recognize(
        self, requests: Sequence[RecognizeRequest], deadline: Deadline | None = None
    ) -> list[RecognizeResponse | BaseException]:
        """Objects found in each request's point cloud."""
        tables = [self._table(r) for r in requests]
        results = self._recognize(
            "recognize", requests, tables, bound_volume=False, deadline=deadline
        )
        found = [r for r in results if isinstance(r, Recognised)]
        wire = iter(_wire_objects(SceneBatch.from_list([r.objects for r in found], dtype=DTYPE)))
        versions = self.versions
        return [
            result if isinstance(result, RequestError)
            else RecognizeResponse(
                objects=[
                    RecognizedObject(shape=o.shape, pose=o.pose, num_points=n, identity=identity)
                    for o, n, identity in zip(
                        next(wire), result.points, result.identities, strict=True
                    )
                ],
                models=versions,
                timing_ms=_NO_TIMING,
                table_z=table.table_z,
                warnings=list(table.warnings),
            )
            for result, table in zip(results, tables, strict=True)
        ]  # fmt: skip

    def _initial(
        self,
        operation: str,
        requests: Sequence[PredictRequest | RolloutRequest],
        tables: Sequence[TableChoice],
        deadline: Deadline | None,
    ) -> tuple[SceneBatch, list[list[SceneObject]], list[list[int]], list[BaseException | None]]:
        """Each request's scene before its first push (given objects, or recognised from its
        cloud) as one float32 batch, the objects as the answers echo them, their identities
        (given objects: their indices) and a per-request error (None where the request can go
        on)."""
        errors: list[BaseException | None] = [None] * len(requests)
        echo: list[list[SceneObject]] = [list(r.objects or []) for r in requests]
        identities = [list(range(len(objects))) for objects in echo]
        clouds = [i for i, r in enumerate(requests) if r.point_cloud is not None]
        if not clouds:
            return wire_scene(echo), echo, identities, errors
        lists = [_scene_objects(objects) for objects in echo]
        try:
            mine = None if deadline is None else deadline.select(torch.tensor(clouds))
            results: list[Recognised | RequestError] | None = self._recognize(
                operation, [requests[i] for i in clouds], [tables[i] for i in clouds],
                bound_volume=True, deadline=mine,
            )  # fmt: skip
        except (ModelNotLoaded, Cancelled) as exc:  # these requests alone: not the GT ones
            results = None
            for i in clouds:
                errors[i] = exc
        found = [(i, r) for i, r in zip(clouds, results or [], strict=False)]
        for i, result in found:
            if isinstance(result, RequestError):
                errors[i] = result
        for i, result in found:
            if isinstance(result, Recognised):
                errors[i] = self._over_budget(requests[i], result)
        ok = [(i, r) for i, r in found if isinstance(r, Recognised) and errors[i] is None]
        if ok:
            shown = _wire_objects(SceneBatch.from_list([r.objects for _, r in ok], dtype=DTYPE))
            for (i, result), objects in zip(ok, shown, strict=True):
                lists[i], echo[i], identities[i] = result.objects, objects, result.identities
        return SceneBatch.from_list(lists, dtype=DTYPE), echo, identities, errors

    def _over_budget(
        self, request: PredictRequest | RolloutRequest, found: Recognised
    ) -> RequestError | None:
        steps = len(request.pushes) if isinstance(request, RolloutRequest) else 1
        voxel = self.gt.measurement.voxel_size
        sizes = found.objects.sizes.tolist()
        return budget.check(sizes, steps, voxel, self.max_work, "point_cloud.points")

    def _pending(
        self,
        operation: str,
        requests: Sequence[PredictRequest | RolloutRequest],
        deadline: Deadline | None,
    ) -> tuple[
        SceneBatch, list[list[SceneObject]], list[list[int]], list[int], list[Any],
        list[TableChoice], Deadline | None,
    ]:  # fmt: skip
        """What predict, rollout and plan start from: the scenes of the requests that can go
        on (:meth:`_initial`), their objects as echoed, their identities, their indices, the
        result list with each other request's error in place, every request's table
        (:meth:`_table`) and the going-on requests' deadline."""
        self._need_dynamics(operation)
        tables = [self._table(r) for r in requests]
        scene, echo, identities, errors = self._initial(operation, requests, tables, deadline)
        ok = [i for i, e in enumerate(errors) if e is None]
        out: list[Any] = [e or _PENDING for e in errors]
        index = torch.tensor(ok, dtype=torch.long)
        mine = None if deadline is None else deadline.select(index)
        chosen = scene if len(ok) == len(requests) else scene.select(index)
        return chosen, [echo[i] for i in ok], [identities[i] for i in ok], ok, out, tables, mine

    def predict(
        self, requests: Sequence[PredictRequest], deadline: Deadline | None = None
    ) -> list[PredictResponse | BaseException]:
        """One push per request: (recognition →) dynamics → repulsion, one pipeline call."""
        scene, echo, identities, ok, out, tables, deadline = self._pending(
            "predict", requests, deadline
        )
        if not ok:
            return out
        start, direction = _push_tensors([requests[i].push for i in ok])
        try:
            step = self.gt.predict(
                scene, start, direction,
                torch.tensor([tables[i].table_z for i in ok], dtype=DTYPE),
                torch.tensor([requests[i].repulsion for i in ok]), check_overlap=True,
                tolerance=self._tolerance([requests[i] for i in ok]), deadline=deadline,
            )  # fmt: skip
        except Cancelled as exc:  # the requests that went on; the others keep their refusals
            for i in ok:
                out[i] = exc
            return out
        answers, infos = _predicted_objects(step, echo, identities)
        assert step.overlapping_before is not None
        overlapping = step.overlapping_before.tolist()
        bad = _out_of_range(step.predicted, step.repulsed)
        versions = self.versions
        for k, i in enumerate(ok):
            if bad[k]:
                out[i] = _prediction_out_of_range("push")
                continue
            out[i] = PredictResponse(
                objects=answers[k],
                repulsion=infos[k],
                overlapping_before=overlapping[k],
                models=versions,
                timing_ms=_NO_TIMING,
                table_z=tables[i].table_z,
                warnings=list(tables[i].warnings),
            )
        return out

    def rollout(
        self, requests: Sequence[RolloutRequest], deadline: Deadline | None = None
    ) -> list[RolloutResponse | BaseException]:
        """Chained pushes (thesis §5.2.2): every request in one ragged pipeline rollout; a
        request whose deadline cut its rollout short gets ``Cancelled``."""
        scene, echo, identities, ok, out, tables, deadline = self._pending(
            "rollout", requests, deadline
        )
        if not ok:
            return out
        longest = max(len(requests[i].pushes) for i in ok)
        pushes = [
            _push_tensors([requests[i].pushes[min(k, len(requests[i].pushes) - 1)] for i in ok])
            for k in range(longest)
        ]
        steps = self.gt.rollout(
            scene,
            [p[0] for p in pushes], [p[1] for p in pushes],
            torch.tensor([tables[i].table_z for i in ok], dtype=DTYPE),
            torch.tensor([requests[i].repulsion for i in ok]),
            push_counts=torch.tensor([len(requests[i].pushes) for i in ok]),
            check_overlap=True, tolerance=self._tolerance([requests[i] for i in ok]),
            deadline=deadline,
        )  # fmt: skip
        answers: dict[int, list[RolloutStep]] = {i: [] for i in ok}
        current = dict(zip(ok, echo, strict=True))
        identity = dict(zip(ok, identities, strict=True))
        bad: set[int] = set()
        for k, step in enumerate(steps):
            active = [ok[j] for j in step.scenes.tolist()]
            wrong = _out_of_range(step.predicted, step.repulsed)
            bad.update(i for i, w in zip(active, wrong, strict=True) if w)
            objects, infos = _predicted_objects(
                step, [current[i] for i in active], [identity[i] for i in active]
            )
            finals = _wire_poses(step.final.positions, step.final.quaternions,
                                 [len(current[i]) for i in active])  # fmt: skip
            for j, i in enumerate(active):
                answers[i].append(
                    RolloutStep(push=requests[i].pushes[k], objects=objects[j], repulsion=infos[j])
                )
                current[i] = [
                    SceneObject(shape=o.shape, pose=pose)
                    for o, pose in zip(current[i], finals[j], strict=True)
                ]
        overlapping = [False] * len(ok)
        if steps:
            assert steps[0].overlapping_before is not None
            overlapping = steps[0].overlapping_before.tolist()
        versions = self.versions
        for j, i in enumerate(ok):
            if len(answers[i]) < len(requests[i].pushes):
                out[i] = Cancelled(
                    f"stopped at its deadline after {len(answers[i])} of "
                    f"{len(requests[i].pushes)} pushes"
                )
                continue
            if i in bad:
                out[i] = _prediction_out_of_range("pushes")
                continue
            out[i] = RolloutResponse(
                steps=answers[i],
                overlapping_before=overlapping[j],
                models=versions,
                timing_ms=_NO_TIMING,
                table_z=tables[i].table_z,
                warnings=list(tables[i].warnings),
            )
        return out


_PENDING: Any = object()


def _cloud(table: TableChoice) -> Tensor:
    """(P, 3) float32: an R-path request's cloud as :meth:`ModelCore._table` left it."""
    assert table.points is not None
    return torch.from_numpy(np.array(table.points, dtype=np.float32))  # a writable copy


__all__ = ["DTYPE", "ModelCore", "ModelNotLoaded", "wire_scene"]
