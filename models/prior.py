"""Segmentation from a prior: the objects the service predicted for the last push claim the
points of the new cloud near their surfaces, so a closed loop keeps each object's identity.

Used by :meth:`sqpd.models.pipeline.RPipeline.recognize_with_prior`. World frame, metres.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from sqpd.models.geometry import normalized_distance
from sqpd.models.point_graph import fill_by_vote, main_piece_only, neighbour_graph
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


def surface_distances(points: Tensor, scene: SceneBatch) -> Tensor:
    """(B, P, N) signed distance (m, negative inside; the first-order estimate of
    :func:`~sqpd.models.geometry.normalized_distance`) of each of the (B, P, 3) points to each
    object of ``scene`` (B scenes of N slots); +inf for padding slots."""
    rotation = quaternion_to_matrix(scene.quaternions.double())  # (B, N, 3, 3)
    local = inverse_transform_points(
        rotation[:, :, None],
        scene.positions.double()[:, :, None],
        points.double()[:, None, :, None],
    )[..., 0, :]  # (B, N, P, 3)
    distance = normalized_distance(
        local, scene.sizes.double()[:, :, None], scene.exponents.double()[:, :, None]
    )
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


def tidy(clouds: Tensor, labels: Tensor, mask: Tensor, radius_factor: float = 2.0) -> Tensor:
    """Claims cleaned on each cloud's radius graph (:func:`~sqpd.models.segmenters.
    neighbour_graph`): a label keeps only its largest connected piece, and points of its other
    pieces take the label most of their neighbours carry (a slightly misplaced prior claims a
    strip of its neighbour along the contact)."""
    out = labels.clone()
    for b in range(labels.shape[0]):
        real = torch.nonzero(mask[b]).squeeze(1)
        if len(real) < 2:
            continue
        points = clouds[b][real].numpy()
        rows, cols = neighbour_graph(points, radius_factor)
        keys = labels[b][real].numpy().astype(np.int64)
        keys = fill_by_vote(main_piece_only(keys, rows, cols), rows, cols)
        out[b, real] = torch.from_numpy(keys)
    return out


def recognize_with_prior(
    pipeline: Recogniser,
    clouds: Tensor,
    table_z: Tensor | float,
    prior: SceneBatch,
    mask: Tensor | None = None,
    reach: float = PRIOR_REACH,
) -> tuple[SceneBatch, Tensor]:
    """:meth:`sqpd.models.pipeline.RPipeline.recognize_with_prior` (see there)."""
    b, p = clouds.shape[:2]
    if prior.num_scenes != b:
        raise ValueError(f"prior has {prior.num_scenes} scenes, clouds {b}")
    mask = torch.ones(b, p, dtype=torch.bool) if mask is None else mask.cpu()
    table = torch.as_tensor(table_z, dtype=torch.float64).cpu().reshape(-1).expand(b)
    cpu_clouds = clouds.detach().to("cpu", torch.float32)
    n = prior.max_objects
    labels = claim(surface_distances(cpu_clouds, prior), mask, reach)
    segmenter = SubsampledSegmenter(pipeline.segmenter, pipeline.segmentation_points)
    segmented = segmenter(clouds, mask).cpu()
    labels = torch.where((labels < 0) & (segmented >= 0), n + segmented, labels)
    labels, kept = compact(tidy(cpu_clouds, labels, mask), pipeline.min_points)
    scene, _ = pipeline.recognize_segments(cpu_clouds, labels, table)
    identities = torch.full(scene.mask.shape, -1, dtype=torch.long)
    for k, old in enumerate(kept):
        ids = torch.tensor(old, dtype=torch.long)
        identities[k, : len(old)] = torch.where(ids < n, ids, torch.full_like(ids, -1))
    return scene, identities
