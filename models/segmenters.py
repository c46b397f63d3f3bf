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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from torch import Tensor

from sqpd.client.schema import SEGMENTERS
from sqpd.models.nets.segmentation import SegmentationNetwork, match_labels


class Segmenter(Protocol):
    """(B, P, 3) clouds and a (B, P) bool mask → (B, P) long labels (−1 = none)."""

    name: str

    def __call__(self, clouds: Tensor, mask: Tensor) -> Tensor: ...


def _check(clouds: Tensor, mask: Tensor) -> None:
    if clouds.ndim != 3 or clouds.shape[-1] != 3:
        raise ValueError(f"clouds must have shape (B, P, 3), got {tuple(clouds.shape)}")
    if mask.shape != clouds.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor of shape {tuple(clouds.shape[:2])}")


def renumber(labels: Tensor, min_points: int = 1) -> Tensor:
    """Labels of each scene renumbered 0 … S−1 by decreasing count; segments with fewer than
    ``min_points`` points (and −1) become −1. (B, P) long → (B, P) long."""
    out = torch.full_like(labels, -1)
    for b in range(labels.shape[0]):
        values, counts = torch.unique(labels[b][labels[b] >= 0], return_counts=True)
        order = torch.argsort(counts, descending=True, stable=True)
        for new, old in enumerate(values[order][counts[order] >= min_points].tolist()):
            out[b][labels[b] == old] = new
    return out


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


#: The neighbour whose median distance sets the cloud's spacing (the 4th: robust to duplicated
#: points and to the clumps of random sampling, unlike the nearest one).
SPACING_NEIGHBOUR = 4


def neighbour_graph(
    points: NDArray[np.float32], radius_factor: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Edges (i, j), both directions, between all points closer than ``radius_factor`` × the
    cloud's spacing (the median distance of a point to its :data:`SPACING_NEIGHBOUR`-th
    nearest neighbour). A radius graph rather than a k-nearest one: duplicated or clumped
    points would fill a point's k nearest with its own clump. A k-d tree keeps it
    O(P log P) in time and memory, so clouds of 200 000 points are fine. (P, 3) → two (E,)."""
    tree = cKDTree(points)
    nth = min(SPACING_NEIGHBOUR, len(points) - 1)
    distances, _ = tree.query(points, k=nth + 1)  # the first is the point itself
    spacing = float(np.median(distances[:, nth]))
    pairs = tree.query_pairs(radius_factor * spacing, output_type="ndarray").astype(np.int64)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return rows, cols


def _components(n: int, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.int32]:
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    labels: NDArray[np.int32] = connected_components(graph, directed=False)[1]
    return labels


def _merge_small(
    pieces: NDArray[np.int64], rows: NDArray[np.int64], cols: NDArray[np.int64], min_points: int
) -> NDArray[np.int64]:
    """Pieces below ``min_points`` join the neighbouring piece they share the most edges with,
    smallest first; pieces with no neighbour stay (and are dropped later by size)."""
    pieces = pieces.copy()
    while True:
        ids, counts = np.unique(pieces, return_counts=True)
        small = ids[counts < min_points]
        merged = False
        for piece in small[np.argsort(counts[counts < min_points])]:
            across = (pieces[rows] == piece) & (pieces[cols] != piece)
            if not across.any():
                continue
            targets, links = np.unique(pieces[cols[across]], return_counts=True)
            pieces[pieces == piece] = targets[np.argmax(links)]
            merged = True
            break
        if not merged:
            return pieces


def _fill_by_vote(
    keys: NDArray[np.int64], rows: NDArray[np.int64], cols: NDArray[np.int64], rounds: int = 20
) -> NDArray[np.int64]:
    """Points with key −1 take the most common key among their linked neighbours, repeated
    until nothing changes; points never reached keep −1."""
    keys = keys.copy()
    for _ in range(rounds):
        open_edge = (keys[rows] < 0) & (keys[cols] >= 0)
        if not open_edge.any():
            break
        pairs, votes = np.unique(
            np.stack([rows[open_edge], keys[cols[open_edge]]], 1), axis=0, return_counts=True
        )
        best = np.lexsort((-votes, pairs[:, 0]))  # per point, the most votes first
        first = np.ones(len(best), dtype=bool)
        first[1:] = pairs[best[1:], 0] != pairs[best[:-1], 0]
        chosen = pairs[best[first]]
        keys[chosen[:, 0]] = chosen[:, 1]
    return keys


def _main_piece_only(
    keys: NDArray[np.int64], rows: NDArray[np.int64], cols: NDArray[np.int64]
) -> NDArray[np.int64]:
    """Keep each key only on its largest connected piece; its other pieces become −1 (a
    fragment of a label that lies on another object, to be filled by that object's vote)."""
    linked = (keys[rows] == keys[cols]) & (keys[rows] >= 0)
    pieces = _components(len(keys), rows[linked], cols[linked]).astype(np.int64)
    out = keys.copy()
    for key in np.unique(keys[keys >= 0]):
        ids, counts = np.unique(pieces[keys == key], return_counts=True)
        if len(ids) > 1:
            out[(keys == key) & (pieces != ids[np.argmax(counts)])] = -1
    return out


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
        from sqpd.models.contact import ContactSegmenter  # it builds on this module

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
    """

    def __init__(self, segmenter: Segmenter, points: int = 2048, seed: int = 0) -> None:
        if points < 1:
            raise ValueError(f"points must be >= 1, got {points}")
        self.segmenter, self.points, self.seed = segmenter, points, seed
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
        return renumber(out)
