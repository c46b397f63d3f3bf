"""The wire schema of the sqpd service (API v1), shared by the service and the client SDK.

Units and frames everywhere: lengths in metres, angles in radians, orientations as unit
quaternions scalar-last (x, y, z, w). Poses are in the request's frame (normally the robot base
frame) whose z-axis points up, away from the table; ``table_z`` is the height of the table top in
that frame.

Every model forbids unknown fields and accepts finite numbers only. Bounds (module constants,
mirrored from the model core so that this module needs no torch):

- superquadric half-lengths ``size`` in [:data:`SIZE_MIN`, :data:`SIZE_MAX`] metres, and at most
  :data:`MAX_TOTAL_VOLUME` m³ of bounding boxes per scene (bounds the voxel work);
- coordinates within ±:data:`COORDINATE_MAX` metres in answers; a request's positions, points,
  push start and ``table_z`` within the workspace, ±:data:`WORKSPACE_MAX` metres (so that a
  prediction, a rollout included, always stays a valid answer);
- superquadric exponents in [:data:`EXPONENT_MIN`, :data:`EXPONENT_MAX`];
- at most :data:`MAX_OBJECTS` objects per scene, :data:`MAX_POINTS` points per cloud and
  :data:`MAX_PUSHES` pushes per rollout;
- a push direction with a non-zero component in the table plane, at most
  :data:`PUSH_MAX_TILT` (as a fraction of its length) out of it; it is normalised, with the
  vertical component removed.

A service may apply lower caps than these (its settings); it passes them to validation as a
context mapping (``max_objects``, ``max_points``, ``max_pushes``).

Arrays: ``point_cloud.points`` is an (N, 3) numpy float32 array once validated; on the wire it
is a list of [x, y, z] triples (JSON) or a binary array ``{dtype, shape, data}`` (msgpack, see
:mod:`sqpd.client.codec`). Small fixed-size vectors (positions, quaternions, sizes) are plain
number arrays in both encodings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from sqpd.client.cloud_crop import crop_points, inside_box

API_VERSION = "v1"
#: Smallest superquadric exponent e1, e2 the models accept (the one definition; sqpd.models
#: imports it).
EXPONENT_MIN = 0.1
#: Largest superquadric exponent (the one definition).
EXPONENT_MAX = 2.0
#: Largest superquadric half-length, metres: a 60 cm object, far beyond the 19 cm of the
#: training data; larger objects would make the voxel work of one request unbounded.
SIZE_MAX = 0.3
#: Smallest superquadric half-length, metres (below it float32 rounding takes over).
SIZE_MIN = 1e-3
#: Largest sum over a scene's objects of their bounding-box volumes 8·a1·a2·a3, m³ (50 litres;
#: 16 of the largest training boxes make 46): it bounds the voxels one request costs.
MAX_TOTAL_VOLUME = 0.05
#: Largest absolute coordinate of an answer, metres (1 km): well inside float32, far beyond any
#: workspace.
COORDINATE_MAX = 1e3
#: Largest absolute coordinate of a request's positions, points, push start and table height,
#: metres: a tabletop scene lies well within it, and a rollout of :data:`MAX_PUSHES` pushes plus
#: repulsion cannot carry a prediction from it to :data:`COORDINATE_MAX`.
WORKSPACE_MAX = 100.0
#: Most objects in one scene.
MAX_OBJECTS = 16
#: Most points in one point cloud.
MAX_POINTS = 200_000
#: Most pushes in one rollout.
MAX_PUSHES = 32
#: How far every push travels, metres: the distance the dynamics network was trained on.
PUSH_DISTANCE = 0.10
#: Largest vertical component of a push direction, as a fraction of its length.
PUSH_MAX_TILT = 0.01
#: Smallest norm of a quaternion or of a push direction's planar part.
MIN_NORM = 1e-6
#: Largest extent of a point cloud along any axis, metres: a tabletop scene spans far less; a
#: cloud spanning more is taken for one in millimetres (or a room), refused with ``points_units``.
CLOUD_EXTENT_MAX = 10.0


def _plain_sequence(value: Any) -> Any:
    """Numpy arrays (from binary msgpack arrays) to Python lists for the tuple fields."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


Finite = Annotated[float, Field(ge=-COORDINATE_MAX, le=COORDINATE_MAX, allow_inf_nan=False)]
WorkspaceMetres = Annotated[
    float,
    Field(
        ge=-WORKSPACE_MAX,
        le=WORKSPACE_MAX,
        allow_inf_nan=False,
        description=f"metres, within ±{WORKSPACE_MAX:g}",
    ),
]
Metres = Annotated[
    float,
    Field(ge=-COORDINATE_MAX, le=COORDINATE_MAX, allow_inf_nan=False, description="metres"),
]
HalfLength = Annotated[
    float,
    Field(ge=SIZE_MIN, le=SIZE_MAX, allow_inf_nan=False, description="half-length, metres"),
]
Exponent = Annotated[float, Field(ge=EXPONENT_MIN, le=EXPONENT_MAX, allow_inf_nan=False)]
Vector3 = Annotated[tuple[Finite, Finite, Finite], BeforeValidator(_plain_sequence)]
WorkspaceVector3 = Annotated[
    tuple[WorkspaceMetres, WorkspaceMetres, WorkspaceMetres], BeforeValidator(_plain_sequence)
]
Quaternion = Annotated[tuple[Finite, Finite, Finite, Finite], BeforeValidator(_plain_sequence)]
Size3 = Annotated[tuple[HalfLength, HalfLength, HalfLength], BeforeValidator(_plain_sequence)]
Exponents2 = Annotated[tuple[Exponent, Exponent], BeforeValidator(_plain_sequence)]
Percent = Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


def _context_cap(info: ValidationInfo, key: str, hard: int) -> int:
    context = info.context
    if isinstance(context, dict):
        value = context.get(key)
        if isinstance(value, int) and 0 < value < hard:
            return value
    return hard


def _check_count(
    count: int, info: ValidationInfo, key: str, hard: int, error: str, message: str
) -> None:
    """Raise ``error`` (``message`` may name ``{cap}`` and ``{count}``) when ``count`` is over
    the cap: ``hard``, or a lower one the validation context sets under ``key``."""
    cap = _context_cap(info, key, hard)
    if count > cap:
        raise PydanticCustomError(error, message, {"cap": cap, "count": count})


def _validate_points(value: Any, info: ValidationInfo) -> NDArray[np.float32]:
    try:
        array = np.asarray(value, dtype=np.float32)
    except (ValueError, TypeError, OverflowError) as exc:
        raise PydanticCustomError(
            "points_type", "points must be an (N, 3) array of numbers (metres): {reason}",
            {"reason": str(exc)[:200]},
        ) from None  # fmt: skip
    if array.size == 0:
        raise PydanticCustomError("points_empty", "points must hold at least one point")
    if array.ndim != 2 or array.shape[1] != 3:
        raise PydanticCustomError(
            "points_shape", "points must have shape (N, 3), got {shape}",
            {"shape": str(tuple(array.shape))},
        )  # fmt: skip
    _check_count(int(array.shape[0]), info, "max_points", MAX_POINTS, "too_many_points",
                 "points must hold at most {cap} points, got {count}")  # fmt: skip
    if not bool(np.isfinite(array).all()):
        raise PydanticCustomError("finite_number", "points must be finite (no NaN or inf)")
    _check_units(array)
    if float(np.abs(array).max()) > WORKSPACE_MAX:
        raise PydanticCustomError(
            "points_out_of_workspace",
            "points must lie within ±{cap} m of the origin in every coordinate",
            {"cap": WORKSPACE_MAX},
        )
    return array


def _check_units(array: NDArray[np.float32]) -> None:
    """Refuse a cloud whose extent says it is not in metres (``points_units``)."""
    extent = array.max(axis=0).astype(np.float64) - array.min(axis=0)
    axis = int(np.argmax(extent))
    if float(extent[axis]) > CLOUD_EXTENT_MAX:
        raise PydanticCustomError(
            "points_units",
            f"points span {float(extent[axis]):.4g} along {'xyz'[axis]}, more than a tabletop "
            f"scene's {CLOUD_EXTENT_MAX:g} m: is the cloud in metres? (millimetres: divide by "
            "1000)",
        )


def _serialize_points(array: NDArray[np.float32]) -> list[list[float]]:
    result: list[list[float]] = array.tolist()
    return result


Points = Annotated[
    NDArray[np.float32],
    PlainValidator(_validate_points),
    PlainSerializer(_serialize_points, when_used="json"),
    WithJsonSchema(
        {
            "type": "array",
            "description": "(N, 3) points x, y, z in metres; in msgpack also a binary array "
            "{dtype: 'float32', shape: [N, 3], data: <little-endian row-major bytes>}",
            "items": {
                "type": "array",
                "items": {"type": "number"},
                "minItems": 3,
                "maxItems": 3,
            },
            "minItems": 1,
            "maxItems": MAX_POINTS,
        }
    ),
]


class WireModel(BaseModel):
    """Base of every wire model: unknown fields are rejected, numbers must be finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# --------------------------------------------------------------------------------- requests


class Shape(WireModel):
    """A superquadric: half-lengths a1, a2, a3 (metres) and exponents e1, e2 (unitless)."""

    size: Size3 = Field(
        description=f"half-lengths a1, a2, a3 along the object's x, y, z axes, metres, "
        f"each in (0, {SIZE_MAX}]"
    )
    exponents: Exponents2 = Field(
        description=f"superquadric exponents e1 (vertical), e2 (horizontal), unitless, each in "
        f"[{EXPONENT_MIN}, {EXPONENT_MAX}]; a box is about (0.2, 0.2), a cylinder (0.2, 1.0)"
    )


class Pose(WireModel):
    """A rigid pose: position (metres) and orientation (unit quaternion x, y, z, w)."""

    position: Vector3 = Field(description="object centre x, y, z, metres")
    orientation: Quaternion = Field(
        description="unit quaternion (x, y, z, w), scalar last; normalised on validation"
    )

    @field_validator("orientation")
    @classmethod
    def _normalised(
        cls, value: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        norm = math.sqrt(sum(c * c for c in value))
        if norm < MIN_NORM:
            raise PydanticCustomError(
                "quaternion_zero", "orientation must be a non-zero quaternion (x, y, z, w)"
            )
        x, y, z, w = (c / norm for c in value)
        return (x, y, z, w)


class SceneObject(WireModel):
    """One object of a scene: its superquadric shape and its pose."""

    shape: Shape
    pose: Pose


class CropBox(WireModel):
    """An axis-aligned box of the request's frame, metres (the workspace)."""

    min: WorkspaceVector3 = Field(description="lowest x, y, z kept, metres")
    max: WorkspaceVector3 = Field(description="highest x, y, z kept, metres")


class PointCloud(WireModel):
    """A point cloud of the scene (table removed or not), metres, in the request's frame."""

    points: Points = Field(description=f"(N, 3) points x, y, z, metres; 1 <= N <= {MAX_POINTS}")
    crop: CropBox | None = Field(
        default=None,
        description="keep only the points inside this box (the workspace) before the table "
        "is removed and the cloud segmented; null: every point",
    )

    @model_validator(mode="after")
    def _crop_keeps_points(self) -> Any:
        if (
            self.crop is not None
            and not inside_box(self.points, self.crop.min, self.crop.max).any()
        ):
            raise PydanticCustomError(
                "crop_empty", "no point of the cloud lies inside crop (min, max), metres"
            )
        return self

    def cropped(self) -> NDArray[np.float32]:
        """(M, 3) float32: the points inside ``crop`` (all of them without one)."""
        if self.crop is None:
            return self.points
        return crop_points(self.points, self.crop.min, self.crop.max)


class Push(WireModel):
    """A straight push: the pusher starts at ``start`` and travels ``PUSH_DISTANCE`` (0.10 m)
    along ``direction``."""

    start: WorkspaceVector3 = Field(
        description=f"pusher start position x, y, z, metres, each within ±{WORKSPACE_MAX:g}"
    )
    direction: Vector3 = Field(
        description="push direction dx, dy, dz in the table plane (|dz| at most 1 % of its "
        "length); any non-zero length; normalised on validation with dz set to 0. The push "
        f"travels {PUSH_DISTANCE} m."
    )

    @field_validator("direction")
    @classmethod
    def _planar_unit(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        dx, dy, dz = value
        planar = math.hypot(dx, dy)
        if planar < MIN_NORM:
            raise PydanticCustomError(
                "push_direction_zero",
                "direction must have a non-zero component in the table plane (dx, dy)",
            )
        if abs(dz) > PUSH_MAX_TILT * math.sqrt(planar * planar + dz * dz):
            raise PydanticCustomError(
                "push_direction_tilted",
                "direction must lie in the table plane: |dz| at most {tilt} of its length",
                {"tilt": PUSH_MAX_TILT},
            )
        return (dx / planar, dy / planar, 0.0)


def _workspace_errors(value: list[SceneObject]) -> list[InitErrorDetails]:
    """An error for every object position coordinate outside ±WORKSPACE_MAX (located at
    ``<index>.pose.position.<axis>`` under the field)."""
    return [
        InitErrorDetails(
            type=PydanticCustomError(
                "position_out_of_workspace",
                "a request's object positions must lie within ±{cap} m",
                {"cap": WORKSPACE_MAX},
            ),
            loc=(i, "pose", "position", axis),
            input=c,
        )
        for i, o in enumerate(value)
        for axis, c in enumerate(o.pose.position)
        if abs(c) > WORKSPACE_MAX
    ]


def check_total_volume(sizes: Sequence[tuple[float, float, float]]) -> None:
    """Raise ``objects_too_large`` when the bounding boxes 8·a1·a2·a3 of ``sizes`` (half-lengths,
    metres) add up to more than :data:`MAX_TOTAL_VOLUME` m³ (the service checks recognised
    objects with it too)."""
    total = sum(8 * math.prod(size) for size in sizes)
    if total > MAX_TOTAL_VOLUME:
        raise PydanticCustomError(
            "objects_too_large",
            f"the objects' bounding boxes add up to {total:.4f} m³, more than "
            f"{MAX_TOTAL_VOLUME} m³",
        )


def _check_objects(value: list[SceneObject] | None, info: ValidationInfo) -> None:
    if value is None:
        return
    _check_count(len(value), info, "max_objects", MAX_OBJECTS, "too_many_objects",
                 "at most {cap} objects per scene, got {count}")  # fmt: skip
    errors = _workspace_errors(value)
    if errors:
        raise ValidationError.from_exception_data("objects", errors)
    check_total_volume([o.shape.size for o in value])


Objects = Annotated[list[SceneObject], Field(min_length=1, max_length=MAX_OBJECTS)]
TableZ = Annotated[
    float | None,
    Field(
        default=None,
        ge=-WORKSPACE_MAX,
        le=WORKSPACE_MAX,
        allow_inf_nan=False,
        description="height of the table top in the request's frame, metres, within "
        f"±{WORKSPACE_MAX:g}; when omitted the service's setting SQPD_TABLE_Z, else inferred "
        "from the objects or the cloud (the answer's table_z, warning 'table_z_inferred')",
    ),
]

#: Segmenters of the R path (:mod:`sqpd.models.segmenters` implements them under these names).
SEGMENTERS = ("euclidean", "learned", "refined", "contact")
SegmenterName = Literal["euclidean", "learned", "refined", "contact"]
#: The service's segmenter for requests that name none (models/EVALUATION.md compares them).
DEFAULT_SEGMENTER: SegmenterName = "contact"
Segmentation = Annotated[
    SegmenterName | None,
    Field(
        default=None,
        description="R path only: how the point cloud is split into objects. 'euclidean': "
        "clustering of the cloud's radius graph; 'learned': the segmentation network's "
        "arg-max; 'refined': the clusters, split by the network where objects touch; "
        "'contact': the clusters, split into upright objects by their top faces. Null: "
        "the service's default (setting SQPD_SEGMENTER; 'contact' unless set). Ignored for "
        "objects.",
    ),
]


#: Bounds of a request's repulsion tolerance, metres.
TOLERANCE_MIN, TOLERANCE_MAX = 0.0002, 0.01
Tolerance = Annotated[
    float | None,
    Field(
        default=None,
        ge=TOLERANCE_MIN,
        le=TOLERANCE_MAX,
        allow_inf_nan=False,
        description=f"deepest penetration the repulsion may leave, metres, in [{TOLERANCE_MIN}, "
        f"{TOLERANCE_MAX}]: measured on the objects' surface samples (the service's default "
        "stopping rule) or on voxel centres (SQPD_REPULSION__STOPPING=voxel). Null: the "
        "service's setting SQPD_REPULSION__TOLERANCE (default 0.001).",
    ),
]


# ------------------------------------------------------------------- prior (closed loop)
PRIOR_DESCRIPTION = (
    f"R path only: the objects expected in the cloud, 0 to {MAX_OBJECTS} (normally the poses "
    "the service predicted for the last push: pose_repulsed, else pose_predicted, with their "
    "shapes), metres, quaternions (x, y, z, w), request frame. Each point of the cloud goes to "
    "the prior object whose surface is nearest within 2 cm; the points none claims are "
    "segmented (segmentation) into new objects; every object is then recognised from its "
    "points. Each answer object's identity says which prior object it continues. Null: no "
    "prior."
)
Prior = Annotated[
    list[SceneObject] | None,
    Field(default=None, max_length=MAX_OBJECTS, description=PRIOR_DESCRIPTION),
]
Identity = Annotated[
    int | None,
    Field(
        default=None,
        ge=0,
        description="the object's identity across a closed loop: with a request prior of K "
        "objects, i < K means the object continues prior[i], i >= K a new object (numbered "
        "K, K+1, … in answer order); without a prior the object's index in the answer. "
        "Null from a service that does not report it.",
    ),
]


def _check_prior(value: list[SceneObject] | None, info: ValidationInfo) -> None:
    """The bounds of ``objects`` (count, workspace, volume) for a request's prior."""
    if value:
        _check_objects(value, info)


def _prior_needs_cloud(prior: list[SceneObject] | None, cloud: PointCloud | None) -> None:
    if prior is not None and cloud is None:
        raise PydanticCustomError(
            "prior_without_point_cloud", "prior is for the R path: it needs point_cloud"
        )


class _SceneInput(WireModel):
    """Either ``objects`` (GT path) or ``point_cloud`` (R path), exactly one."""

    objects: Objects | None = Field(
        default=None,
        description=f"the scene's objects (the GT path), 1 to {MAX_OBJECTS}",
    )
    point_cloud: PointCloud | None = Field(
        default=None, description="the scene as a point cloud (the R path)"
    )
    table_z: TableZ
    segmentation: Segmentation
    prior: Prior

    @field_validator("objects")
    @classmethod
    def _objects_cap(
        cls, value: list[SceneObject] | None, info: ValidationInfo
    ) -> list[SceneObject] | None:
        _check_objects(value, info)
        return value

    @field_validator("prior")
    @classmethod
    def _prior_cap(
        cls, value: list[SceneObject] | None, info: ValidationInfo
    ) -> list[SceneObject] | None:
        _check_prior(value, info)
        return value

    @model_validator(mode="after")
    def _one_input(self) -> Any:
        if (self.objects is None) == (self.point_cloud is None):
            raise PydanticCustomError(
                "objects_xor_point_cloud", "exactly one of 'objects' and 'point_cloud' is required"
            )
        _prior_needs_cloud(self.prior, self.point_cloud)
        return self


class PredictRequest(_SceneInput):
    """``POST /v1/predict``: the poses of the objects after one push.

    Metres, radians, quaternions (x, y, z, w), request frame (normally the robot base).
    """

    push: Push
    repulsion: bool = Field(
        default=True, description="run the repulsion module on the network's prediction"
    )
    tolerance: Tolerance


class RepulseRequest(WireModel):
    """``POST /v1/repulse``: push penetrating objects apart (no push, no network).

    Metres, quaternions (x, y, z, w), request frame.
    """

    objects: Objects = Field(description=f"the scene's objects, 1 to {MAX_OBJECTS}")
    tolerance: Tolerance

    @field_validator("objects")
    @classmethod
    def _objects_cap(cls, value: list[SceneObject], info: ValidationInfo) -> list[SceneObject]:
        _check_objects(value, info)
        return value


class RecognizeRequest(WireModel):
    """``POST /v1/recognize``: superquadrics and poses of the objects in a point cloud."""

    point_cloud: PointCloud
    table_z: TableZ
    segmentation: Segmentation
    prior: Prior

    @field_validator("prior")
    @classmethod
    def _prior_cap(
        cls, value: list[SceneObject] | None, info: ValidationInfo
    ) -> list[SceneObject] | None:
        _check_prior(value, info)
        return value


class RolloutRequest(_SceneInput):
    """``POST /v1/rollout``: chained predictions, each push applied to the previous prediction
    (thesis §5.2.2). Metres, radians, quaternions (x, y, z, w), request frame."""

    pushes: list[Push] = Field(min_length=1, max_length=MAX_PUSHES, description="pushes in order")
    repulsion: bool = Field(default=True, description="repulse after every step")
    tolerance: Tolerance

    @field_validator("pushes")
    @classmethod
    def _pushes_cap(cls, value: list[Push], info: ValidationInfo) -> list[Push]:
        _check_count(len(value), info, "max_pushes", MAX_PUSHES, "too_many_pushes",
                     "at most {cap} pushes per rollout, got {count}")  # fmt: skip
        return value


# -------------------------------------------------------------------------------- responses


class PenetrationStats(WireModel):
    """How much one object penetrates the others, measured on its object-centric voxels: 2 mm
    voxels with the normalized depth by default (setting SQPD_MEASUREMENT__*), the same
    measurement as the tables of models/EVALUATION.md (within a few % of the exact ratio)."""

    ratio: Percent = Field(
        description="share of the object's volume inside other objects, percent (0 to 100)"
    )
    max_depth: NonNegative = Field(
        description="deepest penetration of this object into, or by, any other, metres"
    )


class PredictedPenetration(WireModel):
    """Penetration of one object at the predicted and at the repulsed pose."""

    predicted: PenetrationStats = Field(description="at the network's predicted pose")
    repulsed: PenetrationStats | None = Field(
        default=None, description="at the repulsed pose; null when repulsion was off"
    )


class RepulsedPenetration(WireModel):
    """Penetration of one object before and after repulsion."""

    before: PenetrationStats = Field(description="at the requested pose")
    repulsed: PenetrationStats = Field(description="at the repulsed pose")


class RepulsionInfo(WireModel):
    """What the repulsion module did for the scene."""

    iterations: int = Field(ge=0, description="gradient steps taken")
    converged: bool = Field(
        description="true when the deepest penetration reached the tolerance; false when the "
        "iteration cap stopped first"
    )


class Timing(WireModel):
    """Where the request's time went inside the service, milliseconds."""

    queue: NonNegative = Field(description="waiting in the micro-batcher's queue, ms")
    compute: NonNegative = Field(description="the model call of the request's batch, ms")


class PredictedObject(WireModel):
    """One object of a prediction; poses in the request's frame."""

    shape: Shape
    pose_before: Pose = Field(description="pose before the push (given or recognised)")
    pose_predicted: Pose = Field(description="the dynamics network's pose after the push")
    pose_repulsed: Pose | None = Field(
        default=None, description="the predicted pose after repulsion; null when it was off"
    )
    penetration: PredictedPenetration
    identity: Identity


class RepulsedObject(WireModel):
    """One object of a repulsion answer; poses in the request's frame."""

    shape: Shape
    pose_before: Pose = Field(description="the requested pose")
    pose_repulsed: Pose = Field(description="the pose after repulsion")
    penetration: RepulsedPenetration


class RecognizedObject(WireModel):
    """One object found in a point cloud."""

    shape: Shape
    pose: Pose
    num_points: int = Field(ge=0, description="points of the cloud assigned to the object")
    identity: Identity


ModelVersions = Annotated[
    dict[str, str], Field(description="name → version of every model that served the request")
]
BatchSize = Annotated[
    int, Field(ge=1, description="how many requests shared the model call of this request")
]


class AnswerWarning(WireModel):
    """Something about the request that the answer went on with but the caller should know."""

    code: str = Field(
        description="machine-readable: 'table_z_inferred' (no table_z given: the service "
        "inferred it), 'objects_above_table' / 'objects_below_table' (the objects, or the "
        "cloud, lie farther above or below the given table_z than the tolerance)"
    )
    message: str


Warnings = Annotated[
    list[AnswerWarning],
    Field(description="warnings about the request (also logged); empty when none"),
]
UsedTableZ = Annotated[
    float | None,
    Field(
        description="the table-top height the answer used, metres: the request's, the "
        "service's setting, or inferred (warning 'table_z_inferred')",
    ),
]


class PredictResponse(WireModel):
    """Answer of ``/v1/predict``."""

    objects: list[PredictedObject]
    repulsion: RepulsionInfo | None = Field(default=None, description="null when repulsion was off")
    overlapping_before: bool = Field(
        default=False,
        description="the objects already penetrate each other deeper than the repulsion "
        "tolerance before the push; on the R path a sign that segmentation or recognition "
        "failed (true objects on a table never do)",
    )
    models: ModelVersions
    timing_ms: Timing
    batch_size: BatchSize = 1
    table_z: UsedTableZ = None
    warnings: Warnings = []


class RepulseResponse(WireModel):
    """Answer of ``/v1/repulse``; objects in the order of the request."""

    objects: list[RepulsedObject]
    repulsion: RepulsionInfo
    models: ModelVersions
    timing_ms: Timing
    batch_size: BatchSize = 1
    warnings: Warnings = []


class RecognizeResponse(WireModel):
    """Answer of ``/v1/recognize``."""

    objects: list[RecognizedObject]
    models: ModelVersions
    timing_ms: Timing
    batch_size: BatchSize = 1
    table_z: UsedTableZ = None
    warnings: Warnings = []


class RolloutStep(WireModel):
    """One step of a rollout: the push and the objects after it."""

    push: Push
    objects: list[PredictedObject]
    repulsion: RepulsionInfo | None = None


class RolloutResponse(WireModel):
    """Answer of ``/v1/rollout``: one step per push, in order."""

    steps: list[RolloutStep]
    overlapping_before: bool = Field(
        default=False,
        description="the objects before the first push already penetrate each other deeper "
        "than the repulsion tolerance (see PredictResponse)",
    )
    models: ModelVersions
    timing_ms: Timing
    batch_size: BatchSize = 1
    table_z: UsedTableZ = None
    warnings: Warnings = []


class ModelInfo(WireModel):
    """One model of the service (``GET /v1/models``)."""

    name: str = Field(description="'dynamics', 'recognition', 'segmentation', 'repulsion'")
    loaded: bool
    version: str | None = None
    architecture: str | None = None
    training_data_hash: str | None = None
    metrics: dict[str, float] = Field(default_factory=dict)
    input_shapes: dict[str, list[int | str]] = Field(
        default_factory=dict, description="input name → shape (symbolic dims as strings)"
    )
    output_shapes: dict[str, list[int | str]] = Field(default_factory=dict)
    detail: str | None = Field(default=None, description="why a model is not loaded, or notes")


class ModelsResponse(WireModel):
    """Answer of ``GET /v1/models``."""

    api_version: str = API_VERSION
    models: list[ModelInfo]


# ------------------------------------------------------------------------------------ errors

ErrorCode = Literal[
    "validation_error",
    "decode_error",
    "unsupported_media_type",
    "not_acceptable",
    "payload_too_large",
    "unauthorized",
    "not_found",
    "method_not_allowed",
    "queue_full",
    "overloaded",
    "not_ready",
    "model_not_loaded",
    "timeout",
    "internal_error",
]


class ErrorDetail(WireModel):
    """One problem with a request: which field, which rule, in words."""

    field: str = Field(description="dotted path of the field, e.g. 'objects.0.shape.size.1'")
    rule: str = Field(description="the rule broken, e.g. 'finite_number', 'too_many_points'")
    message: str


class ErrorInfo(WireModel):
    """What went wrong."""

    status: int = Field(description="the HTTP status (also on Zenoh)")
    code: ErrorCode
    message: str
    details: list[ErrorDetail] = Field(default_factory=list)
    model: str | None = Field(default=None, description="the missing model (model_not_loaded)")


class ErrorBody(WireModel):
    """Body of every error answer (HTTP 4xx/5xx and Zenoh error replies)."""

    error: ErrorInfo


def error_details(errors: list[Any], prefix: tuple[str | int, ...] = ()) -> list[ErrorDetail]:
    """ErrorDetails from ``ValidationError.errors(include_url=False, include_context=False,
    include_input=False)``; ``prefix`` is dropped from each location."""
    details = []
    for error in errors:
        loc = tuple(error.get("loc", ()))
        if prefix and loc[: len(prefix)] == prefix:
            loc = loc[len(prefix) :]
        field = ".".join(str(part) for part in loc) or "<body>"
        details.append(
            ErrorDetail(field=field, rule=str(error.get("type", "invalid")), message=error["msg"])
        )
    return details
