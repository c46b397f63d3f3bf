"""The "contact" segmenter and its footprint fits: touching objects on synthetic clouds and on
packed scenes simulated by MuJoCo, against the Euclidean clustering that merges them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.client.schema import SEGMENTERS
from sqpd.models.contact import OFFICIAL_VIEWPOINT, ContactSegmenter
from sqpd.models.footprints import footprint_cost, split_footprints
from sqpd.models.segmenters import EuclideanSegmenter, make_segmenter, matched_iou, segment_counts

SPACING = 0.003


def _grid(rng: np.random.Generator, u_half: float, v_half: float) -> NDArray[np.float64]:
    """(N, 2) jittered grid of :data:`SPACING` over [−u_half, u_half] × [−v_half, v_half]."""
    nu, nv = int(2 * u_half / SPACING), int(2 * v_half / SPACING)
    cells = np.stack(np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij"), -1).reshape(-1, 2)
    grid: NDArray[np.float64] = (cells + rng.uniform(size=(nu * nv, 2))) * SPACING - [
        u_half,
        v_half,
    ]
    return grid


def _box(
    centre: tuple[float, float], half: tuple[float, float, float], seed: int,
    hole: tuple[float, float] | None = None,
) -> NDArray[np.float64]:  # fmt: skip
    """Points on the top and the −x and −y sides of an upright box standing on z = 0 (what a
    camera on the −x, −y side sees), on a jittered grid of :data:`SPACING`; ``hole`` = (x0, x1)
    leaves that band of x out."""
    rng = np.random.default_rng(seed)
    hx, hy, hz = half
    top, front, side = _grid(rng, hx, hy), _grid(rng, hx, hz), _grid(rng, hy, hz)
    points: NDArray[np.float64] = np.concatenate([
        np.column_stack([top, np.full(len(top), 2 * hz)]),
        np.column_stack([front[:, 0], np.full(len(front), -hy), front[:, 1] + hz]),
        np.column_stack([np.full(len(side), -hx), side[:, 0], side[:, 1] + hz]),
    ]) + np.array([centre[0], centre[1], 0.0])  # fmt: skip
    if hole is not None:
        points = points[(points[:, 0] < hole[0]) | (points[:, 0] > hole[1])]
    return points


def _scene(*objects: NDArray[np.float64]) -> tuple[Tensor, Tensor, Tensor]:
    """(1, P, 3) cloud, (1, P) labels and (1,) count of the objects' points."""
    cloud = np.concatenate(objects)
    labels = np.concatenate([np.full(len(o), i) for i, o in enumerate(objects)])
    return (torch.from_numpy(cloud).float()[None], torch.from_numpy(labels)[None],
            torch.tensor([len(objects)]))  # fmt: skip


def _segment(segmenter: object, cloud: Tensor) -> Tensor:
    assert callable(segmenter)
    labels: Tensor = segmenter(cloud, torch.ones(cloud.shape[:2], dtype=torch.bool))
    return labels


def test_touching_boxes_of_different_heights_are_split_where_euclidean_merges_them() -> None:
    low = _box((0.0, 0.0), (0.03, 0.03, 0.02), seed=0)
    tall = _box((0.0605, 0.0), (0.03, 0.03, 0.05), seed=1)  # 0.5 mm gap
    tall = tall[(tall[:, 0] > 0.031) | (tall[:, 2] > 0.04)]  # its side behind the low box
    cloud, truth, count = _scene(low, tall)
    assert int(segment_counts(_segment(EuclideanSegmenter(), cloud))[0]) == 1
    labels = _segment(ContactSegmenter(), cloud)
    assert int(segment_counts(labels)[0]) == 2
    assert float(matched_iou(labels, truth, count)[0]) > 0.97


def test_one_box_stays_whole() -> None:
    cloud, _, _ = _scene(_box((0.0, 0.0), (0.05, 0.02, 0.04), seed=2))
    assert int(segment_counts(_segment(ContactSegmenter(), cloud))[0]) == 1


def test_footprint_cost_tells_one_footprint_from_two_touching_ones() -> None:
    rng = np.random.default_rng(0)
    square = rng.uniform(-0.03, 0.03, size=(400, 2))
    angle = rng.uniform(0, 2 * np.pi, 400)
    radius = 0.03 * np.sqrt(rng.uniform(size=400))[:, None]
    disc = radius * np.stack([np.cos(angle), np.sin(angle)], 1)
    turn = np.pi / 4
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    diamond = rng.uniform(-0.03, 0.03, size=(400, 2)) @ rotation.T + [0.03 + 0.0424 + 0.0005, 0]
    touching = np.concatenate([square, diamond])
    assert footprint_cost(square) < 0.1  # a random sample's hull falls a little short
    assert footprint_cost(disc) < 0.1
    assert footprint_cost(touching) > 0.2
    defaults = ContactSegmenter()
    labels = split_footprints(touching, 20, defaults.split_cost, defaults.split_ratio)
    assert labels.max() == 1
    assert labels[0] != labels[-1]  # the cut follows the contact
    assert (labels[:400] == labels[0]).mean() > 0.95
    assert (labels[400:] == labels[-1]).mean() > 0.95
    assert split_footprints(square, 20, defaults.split_cost, defaults.split_ratio).max() == 0


def test_an_object_cut_in_two_by_a_nearer_one_is_merged_only_when_hidden() -> None:
    """A low box whose middle band is unseen: one object when a tall box stands in the sight
    lines to that band, two when the tall box stands aside."""
    view = (0.05, -0.5, 0.5)
    low = _box((0.05, 0.05), (0.05, 0.05, 0.015), seed=3, hole=(0.04, 0.06))
    for wall_x, expected in ((0.05, 2), (0.3, 3)):
        wall = _box((wall_x, -0.02), (0.015, 0.008, 0.1), seed=4)
        cloud, _, _ = _scene(low, wall)
        labels = _segment(ContactSegmenter(viewpoint=view), cloud)
        assert int(segment_counts(labels)[0]) == expected, wall_x


def test_contact_is_a_named_segmenter_seen_from_the_official_camera() -> None:
    from sqpd.client.sim.camera import official_camera

    assert "contact" in SEGMENTERS
    assert isinstance(make_segmenter("contact", None), ContactSegmenter)
    np.testing.assert_allclose(official_camera().extrinsics.position, OFFICIAL_VIEWPOINT)
    with pytest.raises(ValueError, match="radius_factor"):
        ContactSegmenter(radius_factor=0.0)


def test_packed_mujoco_scenes_are_counted_right_where_euclidean_merges() -> None:
    from sqpd.client.sim.episode import SceneConfig, simulate_scene
    from sqpd.client.sim.task import PlacementConfig

    placement = PlacementConfig(contact_gap=(0.0, 0.002))
    records = [
        simulate_scene(SceneConfig(n_objects=n, size_set="fresh", placement=placement),
                       11, 2, i)[0]
        for i, n in enumerate((2, 3, 3, 4, 4, 2, 3, 4))
    ]  # fmt: skip
    cloud = torch.from_numpy(np.stack([r["cloud_before"] for r in records])).float()
    truth = torch.from_numpy(np.stack([r["labels_before"] for r in records])).long() - 1
    count = torch.tensor([int(r["n_objects"]) for r in records])
    found = {}
    for segmenter in (EuclideanSegmenter(), ContactSegmenter()):
        labels = _segment(segmenter, cloud)
        found[segmenter.name] = (
            int((segment_counts(labels) == count).sum()),
            float(matched_iou(labels, truth, count).mean()),
        )
    print(f"right counts and mean IoU of 8 packed scenes: {found}")
    assert found["euclidean"][0] <= 3
    assert found["contact"][0] >= 6
    assert found["contact"][1] > 0.9


def test_a_horizontal_patch_under_an_objects_top_is_no_top_face() -> None:
    """A side seen at a grazing angle can have noisy normals that look vertical: here a flat
    band of 64 points 1.2 cm above the table, inside the outline of the box's 4 cm high top.
    Something of the object lies above it, so it is no top face of its own."""
    rng = np.random.default_rng(4)
    box = _box((0.0, 0.0), (0.03, 0.03, 0.02), seed=3)
    band = _grid(rng, 0.024, 0.006) + np.array([0.0, -0.023])
    patch = np.column_stack([band, np.full(len(band), 0.012)])
    cloud, _, _ = _scene(np.concatenate([box, patch]))
    assert len(patch) >= 50  # enough to be an object of its own
    counted = ContactSegmenter(covered_face=1.0)  # every horizontal face counts
    assert int(segment_counts(_segment(counted, cloud))[0]) == 2
    assert int(segment_counts(_segment(ContactSegmenter(), cloud))[0]) == 1
