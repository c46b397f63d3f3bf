"""Segmenters of the R path: geometric clustering, learned-label refinement, the overlap check."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sqpd.models.pipeline import overlapping_before
from sqpd.models.scene import SceneBatch
from sqpd.models.segmenters import (
    EuclideanSegmenter,
    LabelSegmenter,
    RefinedSegmenter,
    SubsampledSegmenter,
    make_segmenter,
    matched_iou,
    renumber,
    segment_counts,
)


def _boxes(centres: list[tuple[float, float]], half: float = 0.03) -> SceneBatch:
    n = len(centres)
    positions = torch.tensor([[x, y, half] for x, y in centres], dtype=torch.float64)
    quaternions = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * n, dtype=torch.float64)
    return SceneBatch(
        torch.full((1, n, 3), half, dtype=torch.float64),
        torch.full((1, n, 2), 0.2, dtype=torch.float64),
        positions[None],
        quaternions[None],
        torch.ones(1, n, dtype=torch.bool),
    )


def _cloud(scene: SceneBatch, spacing: float = 0.003, seed: int = 0) -> tuple[Tensor, Tensor]:
    """(1, P, 3) points on the top and side faces of the scene's axis-aligned boxes, on a
    jittered grid of ``spacing`` (a camera's even spread; the table hides the bottoms), and
    (1, P) labels."""
    generator = torch.Generator().manual_seed(seed)
    points, labels = [], []
    for i in range(scene.max_objects):
        half, centre = scene.sizes[0, i].float(), scene.positions[0, i].float()
        faces = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                if axis == 2 and sign < 0:
                    continue
                u, v = [a for a in range(3) if a != axis]
                n_u, n_v = int(2 * half[u] / spacing), int(2 * half[v] / spacing)
                grid = torch.cartesian_prod(torch.arange(n_u), torch.arange(n_v)).float()
                grid = (grid + torch.rand(grid.shape, generator=generator)) * spacing
                face = torch.zeros(len(grid), 3)
                face[:, u], face[:, v] = grid[:, 0] - half[u], grid[:, 1] - half[v]
                face[:, axis] = sign * half[axis]
                faces.append(face + centre)
        cloud = torch.cat(faces)
        points.append(cloud)
        labels.append(torch.full((len(cloud),), i, dtype=torch.long))
    return torch.cat(points)[None], torch.cat(labels)[None]


def _all(cloud: Tensor) -> Tensor:
    return torch.ones(cloud.shape[:2], dtype=torch.bool)


def test_euclidean_separates_objects_a_few_millimetres_apart() -> None:
    scene = _boxes([(0.0, 0.0), (0.07, 0.0), (0.0, 0.075)])  # 10 mm and 15 mm gaps
    cloud, truth = _cloud(scene)
    labels = EuclideanSegmenter()(cloud, _all(cloud))
    assert int(segment_counts(labels)[0]) == 3
    assert float(matched_iou(labels, truth, torch.tensor([3]))[0]) > 0.99


def test_euclidean_merges_touching_objects_and_refined_splits_them_by_the_learned_labels() -> None:
    scene = _boxes([(0.0, 0.0), (0.06, 0.0)])  # faces in contact
    cloud, truth = _cloud(scene)
    assert int(segment_counts(EuclideanSegmenter()(cloud, _all(cloud)))[0]) == 1
    # Learned labels right on most points, with a spread fragment: the far end of object 1
    # (x > 7.5 cm, 1.5 cm away from the contact) says 0.
    noisy = truth.clone()
    noisy[(truth == 1) & (cloud[..., 0] > 0.075)] = 0
    learned = LabelSegmenter(noisy)
    assert float(matched_iou(learned(cloud, _all(cloud)), truth, torch.tensor([2]))[0]) < 0.9
    refined = RefinedSegmenter(learned)(cloud, _all(cloud))
    assert int(segment_counts(refined)[0]) == 2
    assert float(matched_iou(refined, truth, torch.tensor([2]))[0]) > 0.97


def test_segment_numbering_and_matching_do_not_depend_on_label_names() -> None:
    labels = torch.tensor([[5, 5, 5, 2, 2, -1, 9]])
    assert renumber(labels).tolist() == [[0, 0, 0, 1, 1, -1, 2]]
    assert renumber(labels, min_points=2).tolist() == [[0, 0, 0, 1, 1, -1, -1]]
    truth = torch.tensor([[0, 0, 0, 1, 1, 1, 1]])
    a = matched_iou(renumber(labels), truth, torch.tensor([2]))
    b = matched_iou(renumber(torch.tensor([[1, 1, 1, 0, 0, -1, 7]])), truth, torch.tensor([2]))
    assert torch.allclose(a, b)


def test_segmenters_reject_bad_input_and_leave_padding_out() -> None:
    segmenter = EuclideanSegmenter()
    with pytest.raises(ValueError, match="clouds"):
        segmenter(torch.zeros(1, 10, 2), torch.ones(1, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        segmenter(torch.zeros(1, 10, 3), torch.ones(1, 9, dtype=torch.bool))
    with pytest.raises(ValueError, match="segmenter"):
        make_segmenter("kmeans", None)
    with pytest.raises(ValueError, match="network"):
        make_segmenter("learned", None)
    with pytest.raises(ValueError, match="radius_factor"):
        EuclideanSegmenter(radius_factor=0.0)
    cloud, _ = _cloud(_boxes([(0.0, 0.0)]))
    mask = _all(cloud)
    mask[0, 100:] = False  # 100 real points, the rest padding
    labels = segmenter(cloud, mask)
    assert bool((labels[0, 100:] == -1).all())
    assert bool((labels[0, :100] == 0).all())
    empty = segmenter(cloud, torch.zeros_like(mask))
    assert bool((empty == -1).all())


def test_overlap_check_flags_interpenetrating_objects_only() -> None:
    apart = _boxes([(0.0, 0.0), (0.07, 0.0)])
    into = _boxes([(0.0, 0.0), (0.045, 0.0)])  # 15 mm into each other
    flags = overlapping_before(SceneBatch.cat([apart, into]))
    assert flags.tolist() == [False, True]


def test_large_clouds_are_segmented_on_a_subsample_and_every_point_labelled() -> None:
    scene = _boxes([(0.0, 0.0), (0.07, 0.0)])
    cloud, truth = _cloud(scene, spacing=0.001)  # ~40 000 points, far above 2048
    assert cloud.shape[1] > 20000
    whole = SubsampledSegmenter(EuclideanSegmenter(), points=cloud.shape[1])
    sub = SubsampledSegmenter(EuclideanSegmenter(), points=2048, seed=1)
    labels = sub(cloud, _all(cloud))
    assert float((labels >= 0).float().mean()) > 0.99  # stray subsample fragments: left out
    assert float(matched_iou(labels, truth, torch.tensor([2]))[0]) > 0.98
    small, small_truth = _cloud(scene)
    direct = EuclideanSegmenter()(small, _all(small))
    assert torch.equal(whole(small, _all(small)), direct)
    assert float(matched_iou(direct, small_truth, torch.tensor([2]))[0]) > 0.99
