"""The radius graph of a point cloud and the label work on it shared by the graph-based
segmenters (:mod:`sqpd.models.segmenters`, :mod:`sqpd.models.contact`) and the prior
(:mod:`sqpd.models.prior`). Metres; labels −1 = none."""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from torch import Tensor


def check_clouds(clouds: Tensor, mask: Tensor) -> None:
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


def components(n: int, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.int32]:
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    labels: NDArray[np.int32] = connected_components(graph, directed=False)[1]
    return labels


def merge_small(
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


def fill_by_vote(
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


def main_piece_only(
    keys: NDArray[np.int64], rows: NDArray[np.int64], cols: NDArray[np.int64]
) -> NDArray[np.int64]:
    """Keep each key only on its largest connected piece; its other pieces become −1 (a
    fragment of a label that lies on another object, to be filled by that object's vote)."""
    linked = (keys[rows] == keys[cols]) & (keys[rows] >= 0)
    pieces = components(len(keys), rows[linked], cols[linked]).astype(np.int64)
    out = keys.copy()
    for key in np.unique(keys[keys >= 0]):
        ids, counts = np.unique(pieces[keys == key], return_counts=True)
        if len(ids) > 1:
            out[(keys == key) & (pieces != ids[np.argmax(counts)])] = -1
    return out
