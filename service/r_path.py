"""The service's R path before the dynamics: segment each request's cloud, refuse clouds with
more segments than the object cap *before* recognition runs on them, recognise the rest, and
refuse recognised objects that a request could not have given as ``objects``.

Every refusal is a 422 :class:`~sqpd.service.errors.RequestError` for that request alone
(field ``point_cloud.points``), returned in its place: the other requests of the batch go on.
Units: metres; frames: the requests' frame (robot base).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from pydantic_core import PydanticCustomError
from torch import Tensor

from sqpd.client.schema import COORDINATE_MAX, SIZE_MAX, SIZE_MIN, check_total_volume
from sqpd.models.deadline import Deadline, check
from sqpd.models.pipeline import RPipeline, pad_clouds
from sqpd.models.scene import SceneObjects
from sqpd.models.segmenters import Segmenter
from sqpd.service.errors import RequestError, invalid

FIELD = "point_cloud.points"


@dataclass(frozen=True)
class Recognised:
    """One request's recognised scene.

    Attributes:
        objects: the objects, float32 (K, ·) tensors, by decreasing point count.
        points: the cloud's points segmented to each object.
    """

    objects: SceneObjects
    points: list[int]


@dataclass(frozen=True)
class CloudJob:
    """One request's R-path input: (P, 3) float32 points (metres), its table height (metres)
    and the segmenter's name."""

    points: Tensor
    table_z: float
    segmenter: str


def too_many_segments(count: int, cap: int) -> RequestError:
    return invalid(
        FIELD, "too_many_segments",
        f"the cloud splits into {count} segments, more than the cap of {cap} objects per scene",
    )  # fmt: skip


def check_recognised(objects: SceneObjects, bound_volume: bool) -> RequestError | None:
    """A 422 when a recognised object could not be a request's object: a half-length outside
    [SIZE_MIN, SIZE_MAX], a non-finite or far-off pose, or (``bound_volume``: the scene goes on
    to the voxel work of predict and rollout) bounding boxes over MAX_TOTAL_VOLUME."""
    sizes: list[list[float]] = objects.sizes.tolist()
    for k, size in enumerate(sizes):
        if not all(math.isfinite(a) and SIZE_MIN <= a <= SIZE_MAX for a in size):
            shown = ", ".join(f"{a:.3f}" for a in size)
            return invalid(
                FIELD, "recognised_size_out_of_range",
                f"recognised object {k} has half-lengths ({shown}) m, outside "
                f"[{SIZE_MIN}, {SIZE_MAX}] m: the cloud's clusters are not tabletop objects",
            )  # fmt: skip
    poses = torch.cat([objects.positions, objects.quaternions], dim=-1)
    if not bool(torch.isfinite(poses).all()) or bool(
        (objects.positions.abs() > COORDINATE_MAX).any()
    ):
        return invalid(
            FIELD, "recognised_pose_out_of_range",
            f"a recognised pose is not finite or beyond ±{COORDINATE_MAX:g} m",
        )  # fmt: skip
    if bound_volume:
        try:
            check_total_volume([(s[0], s[1], s[2]) for s in sizes])
        except PydanticCustomError as exc:
            return invalid(FIELD, exc.type, f"recognised objects: {exc.message()}")
    return None


def recognise(
    r_path: RPipeline,
    segmenters: Mapping[str, Segmenter],
    jobs: Sequence[CloudJob],
    *,
    max_objects: int,
    bound_volume: bool,
    dtype: torch.dtype = torch.float32,
    deadline: Deadline | None = None,
) -> list[Recognised | RequestError]:
    """Each job's recognised scene or its 422, in job order (one segmentation and one
    recognition call per segmenter named). A cloud with more than ``max_objects`` segments is
    refused before recognition and costs no recognition work. ``deadline`` (the jobs') is
    checked before every segmentation and recognition call (raises ``Cancelled``)."""
    out: list[Recognised | RequestError | None] = [None] * len(jobs)
    for name in dict.fromkeys(job.segmenter for job in jobs):
        index = [i for i, job in enumerate(jobs) if job.segmenter == name]
        clouds, mask = pad_clouds([jobs[i].points for i in index])
        check(deadline, "the segmentation")
        labels = r_path.segment(clouds, mask, segmenters[name])
        segments = (labels.max(-1).values + 1).tolist()
        for k, (i, count) in enumerate(zip(index, segments, strict=True)):
            if count > max_objects:
                out[i] = too_many_segments(count, max_objects)
                labels[k] = -1  # nothing of this cloud is recognised
        table = torch.tensor([jobs[i].table_z for i in index], dtype=torch.float64)
        check(deadline, "the recognition")
        scene, counts = r_path.recognize_segments(clouds, labels, table)
        for k, (i, found) in enumerate(zip(index, scene.to(dtype).to_list(), strict=True)):
            if out[i] is not None:
                continue
            error = check_recognised(found, bound_volume)
            out[i] = error or Recognised(found, counts[k][scene.mask[k]].tolist())
    return [o if o is not None else invalid(FIELD, "internal", "not recognised") for o in out]


__all__ = ["CloudJob", "Recognised", "check_recognised", "recognise", "too_many_segments"]
