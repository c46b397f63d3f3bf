"""Scene-cloud segmenters for the R path: points → object labels.

Every segmenter maps (B, P, 3) clouds (metres, table removed) and a (B, P) mask of real points
to (B, P) long labels: 0 … S−1 for the S objects it found in a scene (numbered by decreasing
point count), −1 for points it leaves out (padding, or fragments too small to be an object).

* :class:`LearnedSegmenter` ("learned"): the arg-max object slot of the segmentation network,
  as in the thesis. Its known failure (§4.5.2): labels spread, so one slot holds fragments of
  several objects and the recognised superquadrics overlap.
* :class:`EuclideanSegmenter` ("euclidean"): no network: connected components of the cloud's
  radius graph (PCL-style Euclidean clustering). Objects that touch merge into one.
* :class:`RefinedSegmenter` ("refined"): the Euclidean clusters, each split by the learned
  labels only where they say that several objects touch: a learned label counts inside a
  cluster when it holds at least ``major_fraction`` of its points; each counted label keeps
  only its largest connected piece, and every other point (minor labels, stray fragments)
  takes the label most of its neighbours carry. Pieces too small to be an object join the
  neighbour they share the most links with.
* :class:`LabelSegmenter` ("ground-truth"): given labels (the dataset's), for Table 4.3.
* :class:`~sqpd.models.contact.ContactSegmenter` ("contact"): the Euclidean clusters split
  into upright objects by their top faces, for objects that touch (after a push).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from torch import Tensor

from sqpd.client.schema import SEGMENTERS
from sqpd.models.contact import ContactSegmenter
from sqpd.models.nets.segmentation import SegmentationNetwork, match_labels
from sqpd.models.point_graph import SPACING_NEIGHBOUR as SPACING_NEIGHBOUR
from sqpd.models.point_graph import check_clouds as _check
from sqpd.models.point_graph import components as _components
from sqpd.models.point_graph import fill_by_vote as _fill_by_vote
from sqpd.models.point_graph import main_piece_only as _main_piece_only
from sqpd.models.point_graph import merge_small as _merge_small
from sqpd.models.point_graph import neighbour_graph as neighbour_graph
from sqpd.models.point_graph import renumber as renumber


class Segmenter(Protocol):
    """(B, P, 3) clouds and a (B, P) bool mask → (B, P) long labels (−1 = none)."""

    name: str

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor: ...


class LearnedSegmenter:
    """The segmentation network's arg-max slot per point."""

    name = "learned"

    def __init__(self, network: SegmentationNetwork) -> None:
        self.network = network.eval()

    def probabilities(self, clouds: Tensor, mask: Tensor) -> Tensor:
        """(B, P, K) slot probabilities on the network's device, float32."""
        device = next(self.network.parameters()).device
        with torch.no_grad():
            probabilities: Tensor = self.network(clouds.to(device, torch.float32), mask.to(device))
        return probabilities

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor:
        _check(clouds, mask)
        labels = self.probabilities(clouds, mask).argmax(-1).cpu()
        return renumber(labels.masked_fill(~mask.cpu(), -1))


class LabelSegmenter:
    """Fixed labels: the dataset's ground truth (the GT-segmentation rows), or labels another
    segmenter already computed for these clouds.

    Args:
        labels: (B, P) int labels of the clouds that will be passed, −1 = none.
        name: what the labels are.
    """

    def __init__(self, labels: Tensor, name: str = "ground-truth") -> None:
        self.labels = labels.long().cpu()
        self.name = name

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor:
        _check(clouds, mask)
        if self.labels.shape != mask.shape:
            raise ValueError(
                f"labels have shape {tuple(self.labels.shape)}, clouds {tuple(mask.shape)}"
            )
        return renumber(self.labels.masked_fill(~mask.cpu(), -1))


class _GraphSegmenter:
    """Shared graph work of :class:`RefinedSegmenter` and :class:`EuclideanSegmenter`.

    Args:
        radius_factor: links only up to this many cloud spacings (see
            :func:`neighbour_graph`). 2.0 measured best on 200 validation clouds (mean IoU
            0.973 before the push; 1.5 splits objects that occlusion thins out, 2.5 and more
            start bridging the gaps between objects).
        min_points: smaller pieces merge into a neighbour, or are dropped.
        major_fraction: within one connected cluster, a learned label splits off its own
            object only with at least this share of the cluster's points (and ``min_points``).
            0.3 measured best of 0.1 / 0.2 / 0.3 on 150 validation clouds; the interim
            network's labels split single objects too often for any of them to beat
            :class:`EuclideanSegmenter` on our data (``models/EVALUATION.md``).
    """

    name = "graph"

    def __init__(
        self,
        radius_factor: float = 2.0,
        min_points: int = 50,
        major_fraction: float = 0.3,
    ) -> None:
        if radius_factor <= 0 or min_points < 1 or not 0 < major_fraction <= 1:
            raise ValueError("min_points must be >= 1, radius_factor > 0, major_fraction in (0, 1]")
        self.radius_factor = radius_factor
        self.min_points, self.major_fraction = min_points, major_fraction

    def _learned(self, clouds: Tensor, mask: Tensor) -> Tensor | None:
        return None

    def _split(
        self, clusters: NDArray[np.int64], learned: NDArray[np.int64] | None
    ) -> NDArray[np.int64]:
        """Per point, a key naming its (cluster, major learned label); −1 = undecided."""
        if learned is None:
            return clusters
        keys = np.full(len(clusters), -1, dtype=np.int64)
        width = int(learned.max()) + 2
        for cluster in np.unique(clusters):
            inside = clusters == cluster
            labels, counts = np.unique(learned[inside], return_counts=True)
            need = max(self.min_points, self.major_fraction * int(inside.sum()))
            major = labels[counts >= need]
            if len(major) <= 1:
                keys[inside] = cluster * width
                continue
            for label in major:
                keys[inside & (learned == label)] = cluster * width + 1 + int(label)
        return keys

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor:
        _check(clouds, mask)
        learned = self._learned(clouds, mask)
        out = torch.full(mask.shape, -1, dtype=torch.long)
        for b in range(clouds.shape[0]):
            real = np.flatnonzero(mask[b].cpu().numpy())
            if len(real) < 2:
                continue
            points = clouds[b].detach().cpu().float().numpy()[real]
            rows, cols = neighbour_graph(points, self.radius_factor)
            clusters = _components(len(real), rows, cols).astype(np.int64)
            keys = self._split(clusters, None if learned is None else learned[b].numpy()[real])
            keys = _fill_by_vote(_main_piece_only(keys, rows, cols), rows, cols)
            same = keys[rows] == keys[cols]
            pieces = _components(len(real), rows[same], cols[same]).astype(np.int64)
            pieces = _merge_small(pieces, rows, cols, self.min_points)
            out[b, torch.from_numpy(real)] = torch.from_numpy(pieces)
        return renumber(out, self.min_points)


class RefinedSegmenter(_GraphSegmenter):
    """Euclidean clusters, split by the learned labels where they say several objects touch."""

    name = "refined"

    def __init__(self, learned: Segmenter, **graph: Any) -> None:
        super().__init__(**graph)
        self.learned = learned

    def _learned(self, clouds: Tensor, mask: Tensor) -> Tensor | None:
        return self.learned(clouds, mask).cpu()


class EuclideanSegmenter(_GraphSegmenter):
    """Connected components of the neighbourhood graph (no network)."""

    name = "euclidean"


def make_segmenter(name: str, network: SegmentationNetwork | None) -> Segmenter:
    """The segmenter called ``name`` (one of :data:`SEGMENTERS`)."""
    if name == "euclidean":
        return EuclideanSegmenter()
    if name == "contact":
        return ContactSegmenter()
    if name not in SEGMENTERS:
        raise ValueError(f"segmenter must be one of {SEGMENTERS}, got {name!r}")
    if network is None:
        raise ValueError(f"segmenter {name!r} needs a segmentation network")
    learned = LearnedSegmenter(network)
    return learned if name == "learned" else RefinedSegmenter(learned)


def matched_iou(labels: Tensor, truth: Tensor, counts: Tensor) -> Tensor:
    """Mean IoU per scene after Hungarian matching of segments to true objects.

    Args:
        labels: (B, P) long predicted labels, −1 = none (any number of segments).
        truth: (B, P) long true labels 0 … counts[b] − 1, −1 = ignore.
        counts: (B,) true objects per scene.

    Returns:
        (B,) mean over each scene's true objects of the IoU with its matched segment (0 for
        an object no segment is matched to).
    """
    slots = max(int(labels.max()) + 1, int(counts.max()), 1)
    one_hot = torch.nn.functional.one_hot(labels.clamp_min(0), slots) * (labels >= 0)[..., None]
    return match_labels(one_hot.float(), truth.long(), counts.long(), hard=False).mean_iou


def segment_counts(labels: Tensor) -> Tensor:
    """(B, P) labels (−1 = none) → (B,) long number of distinct segments per scene."""
    return torch.tensor([len(torch.unique(row[row >= 0])) for row in labels], dtype=torch.long)


class SubsampledSegmenter:
    """Segment a seeded random subsample of at most ``points`` points of each cloud, then give
    every point the label of its nearest subsampled point.

    The networks were trained on 2048-point clouds and their k-nearest-neighbour search is
    quadratic in the points, so a 200 000-point camera cloud must not reach them whole.

    Args:
        segmenter: the segmenter to run on the subsample.
        points: subsample size (clouds with fewer real points are segmented whole).
        seed: seed of the subsample (fixed: the same cloud gets the same labels).
        renumbered: labels renumbered by decreasing count (else the segmenter's own, for
            labels that mean something, as the prior's object slots).
    """

    def __init__(
        self, segmenter: Segmenter, points: int = 2048, seed: int = 0, renumbered: bool = True
    ) -> None:
        if points < 1:
            raise ValueError(f"points must be >= 1, got {points}")
        self.segmenter, self.points, self.seed = segmenter, points, seed
        self.renumbered = renumbered
        self.name = segmenter.name

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor:
        _check(clouds, mask)
        counts = mask.sum(1)
        if counts.numel() == 0 or int(counts.max()) <= self.points:
            return self.segmenter(clouds, mask)
        generator = torch.Generator().manual_seed(self.seed)
        b = clouds.shape[0]
        picks = torch.zeros(b, self.points, dtype=torch.long)
        small = torch.zeros(b, self.points, dtype=torch.bool)
        for i in range(b):
            real = torch.nonzero(mask[i].cpu()).squeeze(1)
            take = real[torch.randperm(len(real), generator=generator)[: self.points]]
            picks[i, : len(take)], small[i, : len(take)] = take, True
        sub = torch.gather(clouds.cpu(), 1, picks[..., None].expand(-1, -1, 3))
        sub_labels = self.segmenter(sub, small)
        out = torch.full(mask.shape, -1, dtype=torch.long)
        for i in range(b):
            real = torch.nonzero(mask[i].cpu()).squeeze(1)
            have = small[i]
            if not bool(have.any()):
                continue
            tree = cKDTree(sub[i][have].numpy())
            nearest = tree.query(clouds[i].cpu()[real].numpy(), k=1)[1]
            out[i, real] = sub_labels[i][have][torch.from_numpy(np.asarray(nearest))]
        return renumber(out) if self.renumbered else out
