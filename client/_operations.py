"""The five operations of the synchronous clients, written once over a transport's ``_op``.

``SqpdClient`` (HTTP) and ``ZenohClient`` inherit them; each supplies ``_op(operation, request,
fields, response_model)``. Units: metres, radians, quaternions (x, y, z, w), request frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from sqpd.client.plan_schema import PlanBudget, PlanRequest, PlanResponse, PlanTask
from sqpd.client.registry import Operation
from sqpd.client.schema import (
    PredictRequest,
    PredictResponse,
    RecognizeRequest,
    RecognizeResponse,
    RepulseRequest,
    RepulseResponse,
    RolloutRequest,
    RolloutResponse,
    SceneObject,
    SegmenterName,
    WireModel,
)

R = TypeVar("R", bound=WireModel)
Objects = Sequence[SceneObject | Mapping[str, Any]]


def prior_from(answer: PredictResponse | RolloutResponse) -> list[SceneObject]:
    """The prior for the next request of a closed loop: the objects of a predict answer (or
    of a rollout's last step) at their final pose (repulsed, else predicted), in answer order,
    so that the next answer's ``identity`` i < len(prior) names the object ``answer`` listed
    at index i."""
    objects = answer.objects if isinstance(answer, PredictResponse) else answer.steps[-1].objects
    return [SceneObject(shape=o.shape, pose=o.pose_repulsed or o.pose_predicted) for o in objects]


class SyncOperations:
    """predict, repulse, recognize, rollout and plan over ``self._op``."""

    def _op(
        self, operation: Operation, request: Any, fields: Mapping[str, Any], model: type[R]
    ) -> R:
        raise NotImplementedError

    def predict(
        self,
        request: PredictRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        push: Any = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
        tolerance: float | None = None,
        prior: Objects | None = None,
    ) -> PredictResponse:
        """Poses after one push (``POST /v1/predict``).

        Args:
            request: a :class:`PredictRequest` (or its dict); or the keyword fields:
            objects: the scene's superquadrics and poses (GT path), or
            point_cloud: (N, 3) float array, metres, request frame (R path);
            push: a :class:`Push`, its dict, or ``(start, direction)``: start (3,) metres,
                direction (3,) in the table plane; it travels 0.10 m;
            table_z: table-top height, metres (None: the setting, else inferred; see warnings);
            repulsion: repulse the prediction (the service's default, on, when None).
            segmentation: R path: "euclidean", "learned", "refined" or "contact" (the
                service's default when None).
            tolerance: deepest penetration repulsion may leave, metres, in [0.0002, 0.01]
                (the service's setting when None).
            prior: R path: the objects expected in the cloud, normally
                :func:`prior_from` the last answer; each answer object's ``identity`` then
                says which of them it continues (< len(prior)) or that it is new.
        """
        fields = {"objects": objects, "point_cloud": point_cloud, "push": push,
                  "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation, "tolerance": tolerance,
                  "prior": prior}  # fmt: skip
        return self._op("predict", request, fields, PredictResponse)

    def repulse(
        self,
        request: RepulseRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        tolerance: float | None = None,
    ) -> RepulseResponse:
        """Push penetrating objects apart (``POST /v1/repulse``); poses in metres, (x, y, z, w);
        ``tolerance`` as in :meth:`predict`."""
        return self._op(
            "repulse", request, {"objects": objects, "tolerance": tolerance}, RepulseResponse
        )

    def recognize(
        self,
        request: RecognizeRequest | Mapping[str, Any] | None = None,
        *,
        point_cloud: Any = None,
        table_z: float | None = None,
        segmentation: SegmenterName | None = None,
        prior: Objects | None = None,
    ) -> RecognizeResponse:
        """Superquadrics and poses in a point cloud ((N, 3) metres) (``POST /v1/recognize``);
        ``segmentation`` and ``prior`` as in :meth:`predict`."""
        fields = {"point_cloud": point_cloud, "table_z": table_z,
                  "segmentation": segmentation, "prior": prior}  # fmt: skip
        return self._op("recognize", request, fields, RecognizeResponse)

    def rollout(
        self,
        request: RolloutRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        pushes: Sequence[Any] | None = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
        tolerance: float | None = None,
        prior: Objects | None = None,
    ) -> RolloutResponse:
        """Chained predictions, one step per push (``POST /v1/rollout``); fields as
        :meth:`predict`, ``pushes`` a list of pushes in order."""
        fields = {"objects": objects, "point_cloud": point_cloud, "pushes": pushes,
                  "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation, "tolerance": tolerance,
                  "prior": prior}  # fmt: skip
        return self._op("rollout", request, fields, RolloutResponse)

    def plan(
        self,
        request: PlanRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        task: PlanTask | Mapping[str, Any] | None = None,
        budget: PlanBudget | Mapping[str, Any] | None = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
    ) -> PlanResponse:
        """Ranked candidate push sequences for a task (``POST /v1/plan``).

        Args:
            request: a :class:`PlanRequest` (or its dict); or the keyword fields:
            objects, point_cloud, table_z, segmentation: the scene, as :meth:`predict`;
            task: e.g. ``{"move": {"target": 0, "goal": [0.4, 0.1]}}`` (metres) or
                ``{"singulate": {"distance": 0.1}}``, optionally both with weights and
                ``bounds``;
            budget: ``{"candidates": 300, "horizon": 1, "seed": 0}`` and optionally
                ``cem_iterations``, ``elite_fraction``, ``top``;
            repulsion: repulse every predicted step (the service's default, on, when None).

        Execute ``answer.candidates[0].steps[0].push.push`` and plan again.
        """
        fields = {"objects": objects, "point_cloud": point_cloud, "task": task,
                  "budget": budget, "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation}  # fmt: skip
        return self._op("plan", request, fields, PlanResponse)
