"""The service's R path before the dynamics: segment each request's cloud, refuse clouds with
more segments than the object cap *before* recognition runs on them, recognise the rest, and
refuse recognised objects that a request could not have given as ``objects``.

A request may carry a ``prior`` (the objects it expects, normally the last push's prediction):
its cloud is then segmented by :func:`sqpd.models.prior.segment_with_prior`, and each
recognised object reports the prior object it continues (:func:`answer_identities`).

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
from sqpd.models.prior import segment_with_prior
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.segmenters import Segmenter
from sqpd.service.errors import RequestError, invalid

FIELD = "point_cloud.points"


@dataclass(frozen=True)
class Recognised:
    """One request's recognised scene.

    Attributes:
        objects: the objects, float32 (K, ·) tensors, by decreasing point count (with a
            prior: the prior's order, new objects after them).
        points: the cloud's points segmented to each object.
        identities: each object's identity on the wire (:func:`answer_identities`).
    """

    objects: SceneObjects
    points: list[int]
    identities: list[int]


@dataclass(frozen=True)
class CloudJob:
    """One request's R-path input: (P, 3) float32 points (metres), its table height (metres),
    the segmenter's name and the prior objects it expects (None: no prior)."""

    points: Tensor
    table_z: float
    segmenter: str
    prior: SceneObjects | None = None


def answer_identities(continued: Sequence[int], prior_count: int) -> list[int]:
    """Wire identities of a scene's recognised objects: ``continued[k]`` (the prior slot object
    k continues, −1 for a new one) where it is one, else ``prior_count``, ``prior_count + 1``,
    … in answer order. Without a prior (``prior_count`` 0, all −1) the answer's indices."""
    fresh = iter(range(prior_count, prior_count + len(continued)))
    return [c if c >= 0 else next(fresh) for c in continued]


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


def _segment(
    r_path: RPipeline, segmenter: Segmenter, jobs: Sequence[CloudJob], clouds: Tensor, mask: Tensor
) -> tuple[Tensor, Tensor | None]:
    """(B, P) labels of ``jobs``' padded clouds and, when they carry a prior (all or none do),
    (B, S) the prior slot each label continues (−1 new)."""
    priors = [job.prior for job in jobs]
    if priors[0] is None:
        return r_path.segment(clouds, mask, segmenter), None
    expected = SceneBatch.from_list([p for p in priors if p is not None])
    return segment_with_prior(r_path, clouds, expected, mask, segmenter=segmenter)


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
    recognition call per segmenter named, with and without a prior). A cloud with more than
    ``max_objects`` segments is refused before recognition and costs no recognition work.
    ``deadline`` (the jobs') is checked before every segmentation and recognition call (raises
    ``Cancelled``)."""
    out: list[Recognised | RequestError | None] = [None] * len(jobs)
    for name, with_prior in dict.fromkeys((job.segmenter, job.prior is not None) for job in jobs):
        index = [
            i for i, job in enumerate(jobs)
            if job.segmenter == name and (job.prior is not None) == with_prior
        ]  # fmt: skip
        clouds, mask = pad_clouds([jobs[i].points for i in index])
        check(deadline, "the segmentation")
        labels, continued = _segment(r_path, segmenters[name], [jobs[i] for i in index], clouds,
                                     mask)  # fmt: skip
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
            real = scene.mask[k]
            prior = jobs[i].prior
            ids = (
                [-1] * int(real.sum())
                if continued is None
                else continued[k, : len(real)][real].tolist()
            )
            identities = answer_identities(ids, 0 if prior is None else len(prior.sizes))
            out[i] = error or Recognised(found, counts[k][real].tolist(), identities)
    return [o if o is not None else invalid(FIELD, "internal", "not recognised") for o in out]


__all__ = [
    "CloudJob", "Recognised", "answer_identities", "check_recognised", "recognise",
    "too_many_segments",
]  # fmt: skip
