"""Segmentation with a prior: the objects the service predicted for the last push claim the
points of the new cloud near their surfaces; the claims name the segmenter's segments (so a
closed loop keeps each object's identity) and split those that hold two prior objects.

Used by :meth:`sqpd.models.pipeline.RPipeline.recognize_with_prior`. World frame, metres.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from torch import Tensor

from sqpd.models.geometry import normalized_distance
from sqpd.models.point_graph import renumber
from sqpd.models.poses import inverse_transform_points, quaternion_to_matrix
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import Segmenter, SubsampledSegmenter


class Recogniser(Protocol):
    """What :func:`recognize_with_prior` needs of :class:`sqpd.models.pipeline.RPipeline`."""

    segmenter: Segmenter
    segmentation_points: int
    min_points: int

    def recognize_segments(
        self, clouds: Tensor, labels: Tensor, table_z: Tensor | float
    ) -> tuple[SceneBatch, Tensor]: ...


#: A point farther than this (m) from every prior object's surface is claimed by none: the
#: prediction's error is about 1 cm, the objects' size 2–19 cm.
PRIOR_REACH = 0.02
#: A segment no prior object claimed continues an unmatched one only when the median distance
#: of its points to that object's surface is below this (m): a push moves an object up to
#: ~10 cm, the prediction's error is about 1 cm, and a wrong continuation is worse than a new
#: object.
MATCH_GATE = 0.04


def surface_distances(points: Tensor, scene: SceneBatch) -> Tensor:
    """(B, P, N) signed distance (m, negative inside; the first-order estimate of
    :func:`~sqpd.models.geometry.normalized_distance`) of each of the (B, P, 3) points to each
    object of ``scene`` (B scenes of N slots), measured in the object's column: a point above
    (or below) an object counts as at its top (bottom) face, so only the horizontal distance
    to the footprint is left. +inf for padding slots.

    Objects stand upright on the table, so a point over an object's footprint is that
    object's; and the recognised heights are less sure than the footprints (a tall object
    recognised 4 cm tall left its top points 8 cm from its surface, unclaimed, and its
    identity was lost in the closed loop)."""
    rotation = quaternion_to_matrix(scene.quaternions.double())  # (B, N, 3, 3)
    local = inverse_transform_points(
        rotation[:, :, None],
        scene.positions.double()[:, :, None],
        points.double()[:, None, :, None],
    )[..., 0, :]  # (B, N, P, 3)
    sizes = scene.sizes.double()[:, :, None]  # (B, N, 1, 3)
    height = sizes[..., 2]
    column = torch.cat([local[..., :2], torch.minimum(local[..., 2:], height[..., None])
                        .maximum(-height[..., None])], -1)  # fmt: skip
    distance = normalized_distance(column, sizes, scene.exponents.double()[:, :, None])
    distance = distance.masked_fill(~scene.mask[:, :, None], float("inf"))
    return distance.transpose(1, 2)


def claim(distances: Tensor, mask: Tensor, reach: float = PRIOR_REACH) -> Tensor:
    """(B, P) long: the object whose surface each point is nearest to (the deepest one where it
    is inside several), −1 where none is within ``reach`` or the point is padding."""
    nearest, index = distances.min(-1)
    return torch.where((nearest < reach) & mask, index, torch.full_like(index, -1))


def compact(labels: Tensor, min_points: int) -> tuple[Tensor, list[list[int]]]:
    """Labels renumbered 0 … S_b−1 per scene in increasing order of the old label (not by
    count, so that the prior's order survives), labels with fewer than ``min_points`` points
    dropped (−1); and, per scene, the old label of each new one."""
    out = torch.full_like(labels, -1)
    kept: list[list[int]] = []
    for b in range(labels.shape[0]):
        values, counts = torch.unique(labels[b][labels[b] >= 0], return_counts=True)
        old = values[counts >= min_points].tolist()
        for new, value in enumerate(old):
            out[b][labels[b] == value] = new
        kept.append(old)
    return out, kept


def _name_segments(
    points: NDArray[np.float32],
    segments: NDArray[np.int64],
    distances: NDArray[np.float64],
    reach: float,
    min_points: int,
) -> NDArray[np.int64]:
    """One cloud's keys: prior slot j (< N) or a new object (≥ N), −1 none; ``distances``
    (P, N) from each point to each prior object (:func:`surface_distances`).

    Each prior slot names the segment holding most of its claims (:func:`claim`; if at least
    ``min_points``); a segment named by several slots (objects the segmenter merged) is split
    along their claims, its other points going to the nearest claimed point. The segments no
    slot named and the slots that named none are then paired by Hungarian matching on the
    median distance of the segment's points to the slot's object, up to :data:`MATCH_GATE`
    (a prediction a few cm off claims too few points of a small object: its identity was lost
    in the closed loop); a segment still unnamed is a new object. Unclaimed points of a named
    segment stay with it: a pushed object often ends a few cm from its prediction, and cutting
    off its unclaimed part (tried: as a new object where it lies over 4 cm from every prior
    surface) split objects in the closed loop: wrong count 12.5 % after 5 pushes with the
    contact segmenter, 2.5 % without the prior)."""
    n = distances.shape[1]
    claims = claim(torch.from_numpy(distances)[None], torch.ones(1, len(points), dtype=torch.bool),
                   reach)[0].numpy()  # fmt: skip
    keys = np.full_like(segments, -1)
    real = segments >= 0
    pairs, votes = np.unique(np.stack([claims[real], segments[real]], 1)[claims[real] >= 0],
                             axis=0, return_counts=True)  # fmt: skip
    ids = np.unique(segments[real])
    tally = np.zeros((n, len(ids)), dtype=np.int64)  # claims of slot j in segment ids[s]
    if len(pairs):
        tally[pairs[:, 0], np.searchsorted(ids, pairs[:, 1])] = votes
    namers: dict[int, list[int]] = {}
    for slot, column in zip(*linear_sum_assignment(tally, maximize=True), strict=True):
        if tally[slot, column] >= min_points:
            namers[int(ids[column])] = [int(slot)]
    named = {slots[0] for slots in namers.values()}
    for slot in range(n):
        if slot not in named and tally[slot].max(initial=0) >= min_points:
            namers.setdefault(int(ids[int(np.argmax(tally[slot]))]), []).append(slot)
    unnamed = [int(s) for s in ids if int(s) not in namers]
    free = [j for j in range(n) if np.isfinite(distances[0, j])
            and all(j not in slots for slots in namers.values())]  # fmt: skip
    if unnamed and free:
        cost = np.array([[float(np.median(distances[segments == s][:, j])) for j in free]
                         for s in unnamed])  # fmt: skip
        for row, col in zip(*linear_sum_assignment(cost), strict=True):
            if cost[row, col] < MATCH_GATE:
                namers[unnamed[row]] = [free[col]]
    fresh = n
    for segment in ids.tolist():
        inside = np.flatnonzero(segments == segment)
        slots = namers.get(segment, [])
        if not slots:
            keys[inside], fresh = fresh, fresh + 1
        elif len(slots) == 1:
            keys[inside] = slots[0]
        else:
            own = np.where(np.isin(claims[inside], slots), claims[inside], -1)
            claimed = own >= 0
            keys[inside[claimed]] = own[claimed]
            if not claimed.all():
                _, near = cKDTree(points[inside[claimed]]).query(points[inside[~claimed]])
                keys[inside[~claimed]] = own[claimed][near]
    return keys


class PriorSegmenter:
    """A segmenter whose segments a prior names (:func:`_name_segments`): (B, P) labels are
    prior slots (< ``prior.max_objects``) or new objects (≥), −1 none, not renumbered.

    Args:
        segmenter: segments the clouds first.
        prior: B scenes of the objects expected, world frame.
        reach: how far from a prior surface a point may be claimed, metres.
        min_points: fewest claims that name a segment, fewest points of a segment.
    """

    name = "prior"

    def __init__(
        self, segmenter: Segmenter, prior: SceneBatch, reach: float, min_points: int
    ) -> None:
        self.segmenter, self.prior, self.reach, self.min_points = (
            segmenter,
            prior,
            reach,
            min_points,
        )

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor:
        mask = mask.cpu()
        cpu_clouds = clouds.detach().to("cpu", torch.float32)
        distances = surface_distances(cpu_clouds, self.prior)
        segmented = renumber(self.segmenter(clouds, mask).cpu(), self.min_points)
        segmented = segmented.masked_fill(~mask, -1)
        labels = torch.full_like(segmented, -1)
        for k in range(len(labels)):
            real = torch.nonzero(mask[k]).squeeze(1)
            keys = _name_segments(
                cpu_clouds[k][real].numpy(), segmented[k][real].numpy().astype(np.int64),
                distances[k][real].numpy(), self.reach, self.min_points,
            )  # fmt: skip
            labels[k, real] = torch.from_numpy(keys)
        return labels


def segment_with_prior(
    pipeline: Recogniser,
    clouds: Tensor,
    prior: SceneBatch,
    mask: Tensor | None = None,
    reach: float = PRIOR_REACH,
    segmenter: Segmenter | None = None,
) -> tuple[Tensor, Tensor]:
    """The segmentation half of :func:`recognize_with_prior`: (B, P) long labels 0 … S_b−1
    (−1 for dropped points and padding; slots in the prior's order, new objects after them),
    as :meth:`~sqpd.models.pipeline.RPipeline.segment` returns them, and (B, S) long
    identities: the prior slot each label continues, −1 for a new object or padding.

    The cloud is segmented first (``segmenter``, the pipeline's when None); each point is
    claimed by the prior object whose surface is nearest within ``reach`` (:func:`claim`),
    and the claims name, split and extend the segments (:class:`PriorSegmenter`): the prior
    never splits an object the segmenter found whole unless two prior objects claim it, so a
    prediction a few cm off does not cut an object. Clouds of more than the pipeline's
    ``segmentation_points`` are named on a subsample, as they are segmented."""
    b, p = clouds.shape[:2]
    if prior.num_scenes != b:
        raise ValueError(f"prior has {prior.num_scenes} scenes, clouds {b}")
    mask = torch.ones(b, p, dtype=torch.bool) if mask is None else mask.cpu()
    n = prior.max_objects
    named = PriorSegmenter(segmenter or pipeline.segmenter, prior, reach, pipeline.min_points)
    chosen = SubsampledSegmenter(named, pipeline.segmentation_points, renumbered=False)
    labels, kept = compact(chosen(clouds, mask).cpu().masked_fill(~mask, -1), pipeline.min_points)
    identities = torch.full((b, max([1, *map(len, kept)])), -1, dtype=torch.long)
    for k, old in enumerate(kept):
        ids = torch.tensor(old, dtype=torch.long)
        identities[k, : len(old)] = torch.where(ids < n, ids, torch.full_like(ids, -1))
    return labels, identities


def recognize_with_prior(
    pipeline: Recogniser,
    clouds: Tensor,
    table_z: Tensor | float,
    prior: SceneBatch,
    mask: Tensor | None = None,
    reach: float = PRIOR_REACH,
    segmenter: Segmenter | None = None,
) -> tuple[SceneBatch, Tensor]:
    """:meth:`sqpd.models.pipeline.RPipeline.recognize_with_prior` (see there)."""
    b = clouds.shape[0]
    table = torch.as_tensor(table_z, dtype=torch.float64).cpu().reshape(-1).expand(b)
    labels, identities = segment_with_prior(pipeline, clouds, prior, mask, reach, segmenter)
    cpu_clouds = clouds.detach().to("cpu", torch.float32)
    scene, _ = pipeline.recognize_segments(cpu_clouds, labels, table)
    return scene, identities[:, : scene.max_objects]
