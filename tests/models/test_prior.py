"""Recognition with a prior (RPipeline.recognize_with_prior) on packed scenes simulated by
MuJoCo, with the bundled recognition network: identities kept, touching objects told apart."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from torch import Tensor

from sqpd.client.sim.dataset_format import TABLE_Z
from sqpd.models.checkpoints import load_recognition
from sqpd.models.pipeline import RPipeline
from sqpd.models.prior import PRIOR_REACH, PriorSegmenter, claim, compact, surface_distances
from sqpd.models.scene import SceneBatch, SceneObjects
from sqpd.models.segmenters import (
    EuclideanSegmenter,
    LabelSegmenter,
    make_segmenter,
    segment_counts,
)


@pytest.fixture(scope="module")
def packed() -> list[dict[str, NDArray[Any]]]:
    """Before-push records of 4 packed scenes of 3 and 4 objects (real MuJoCo)."""
    from sqpd.client.sim.episode import SceneConfig, simulate_scene
    from sqpd.client.sim.task import PlacementConfig

    placement = PlacementConfig(contact_gap=(0.0, 0.002))
    return [
        simulate_scene(SceneConfig(n_objects=n, size_set="fresh", placement=placement), 21, 2,
                       i)[0]
        for i, n in enumerate((3, 4, 3, 4))
    ]  # fmt: skip


def _prior(record: dict[str, NDArray[Any]], order: list[int], seed: int) -> SceneObjects:
    """The record's objects in ``order``, moved 12 mm and turned up to 5° (a prediction)."""
    rng = np.random.default_rng(seed)
    take = np.array(order)
    positions = record["positions_before"][take].copy()
    heading = rng.uniform(0, 2 * np.pi, size=len(take))
    positions[:, :2] += 0.012 * np.stack([np.cos(heading), np.sin(heading)], 1)
    yaw = 2 * np.arctan2(
        record["quaternions_before"][take, 2], record["quaternions_before"][take, 3]
    )
    yaw += rng.uniform(-0.09, 0.09, size=len(take))
    quaternions = np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], 1)
    arrays = (record["sq_size"][take], record["sq_exponents"][take], positions, quaternions)
    return SceneObjects(*(torch.from_numpy(np.ascontiguousarray(a)).double() for a in arrays))


def test_the_prior_keeps_identities_and_separates_touching_objects(
    packed: list[dict[str, NDArray[Any]]], bundled_weights: Path
) -> None:
    torch.set_num_threads(1)
    pipeline = RPipeline(EuclideanSegmenter(), load_recognition(bundled_weights / "recognition"),
                         None)  # fmt: skip
    clouds = torch.from_numpy(np.stack([r["cloud_before"] for r in packed])).float()
    orders = [list(range(int(r["n_objects"])))[::-1] for r in packed]  # reversed: not by size
    prior = SceneBatch.from_list(
        [_prior(r, o, k) for k, (r, o) in enumerate(zip(packed, orders, strict=True))]
    )
    scene, identities = pipeline.recognize_with_prior(clouds, TABLE_Z, prior)
    without = segment_counts(
        EuclideanSegmenter()(clouds, torch.ones(clouds.shape[:2], dtype=torch.bool))
    )
    counts = torch.tensor([int(r["n_objects"]) for r in packed])
    assert int((without == counts).sum()) <= 1  # the clustering merges the touching objects
    errors = []
    for b, record in enumerate(packed):
        n = int(record["n_objects"])
        assert sorted(identities[b][scene.mask[b]].tolist()) == list(range(n))
        for slot in range(n):
            truth = record["positions_before"][orders[b][int(identities[b, slot])], :2]
            error = float(np.linalg.norm(scene.positions[b, slot, :2].numpy() - truth))
            errors.append(error)
    print(f"recognised centre errors with the prior (cm): {np.round(np.array(errors) * 100, 2)}")
    # Recognised from the points, not the prior (12 mm off every object) copied back.
    assert float(np.median(errors)) < 0.004
    assert max(errors) < 0.02
    # An object the prior does not hold is a new one (identity -1) where the segmenter finds
    # it apart; the clustering merges it with a held one, which then keeps it.
    partial = SceneBatch.from_list([_prior(packed[1], [0, 1, 2], 9)])
    scene, identities = pipeline.recognize_with_prior(clouds[1:2], TABLE_Z, partial)
    assert sorted(identities[0][scene.mask[0]].tolist()) == [0, 1, 2]
    contact = make_segmenter("contact", None)
    scene, identities = pipeline.recognize_with_prior(clouds[1:2], TABLE_Z, partial,
                                                      segmenter=contact)  # fmt: skip
    assert sorted(identities[0][scene.mask[0]].tolist()) == [-1, 0, 1, 2]


def test_claim_and_compact_keep_the_prior_order() -> None:
    prior = SceneBatch.from_list([SceneObjects(
        torch.full((2, 3), 0.02, dtype=torch.float64), torch.full((2, 2), 0.2, dtype=torch.float64),
        torch.tensor([[0.0, 0.0, 0.02], [0.1, 0.0, 0.02]], dtype=torch.float64),
        torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2, dtype=torch.float64))])  # fmt: skip
    points = torch.tensor([[[0.0, 0.0, 0.041], [0.1, 0.021, 0.02], [0.05, 0.0, 0.02],
                            [0.1, 0.0, 0.2]]])  # fmt: skip
    labels = claim(surface_distances(points, prior), torch.ones(1, 4, dtype=torch.bool))
    # 3 cm from either: not claimed; 16 cm above object 1: in its column, so claimed (the
    # objects stand upright, and their recognised heights are less sure than their footprints).
    assert labels.tolist() == [[0, 1, -1, 1]]
    compacted, kept = compact(torch.tensor([[5, 5, 2, 2, 2, -1, 7]]), min_points=2)
    assert compacted.tolist() == [[1, 1, 0, 0, 0, -1, -1]]
    assert kept == [[2, 5]]


def test_a_cloud_beyond_the_segmentation_points_is_named_on_a_subsample(
    packed: list[dict[str, NDArray[Any]]], bundled_weights: Path
) -> None:
    torch.set_num_threads(1)
    pipeline = RPipeline(EuclideanSegmenter(), load_recognition(bundled_weights / "recognition"),
                         None, segmentation_points=1024)  # fmt: skip
    record = packed[0]
    n = int(record["n_objects"])
    cloud = torch.from_numpy(record["cloud_before"]).float()[None]  # 2048 points > 1024
    order = list(range(n))[::-1]
    prior = SceneBatch.from_list([_prior(record, order, 3)])
    scene, identities = pipeline.recognize_with_prior(cloud, TABLE_Z, prior)
    assert sorted(identities[0][scene.mask[0]].tolist()) == list(range(n))
    for slot in range(n):
        truth = record["positions_before"][order[int(identities[0, slot])], :2]
        assert float(np.linalg.norm(scene.positions[0, slot, :2].numpy() - truth)) < 0.01


def test_a_segment_too_far_from_its_prediction_for_claims_is_matched_by_distance() -> None:
    """Two upright boxes 2 cm apart; the prior has the small one 4 cm off (too far for its
    2 cm claims) and the two in the other order. The claims name the big one, the gated
    distance match the small one; a third segment far from every prior object is new."""
    box = torch.tensor([0.03, 0.03, 0.02], dtype=torch.float64)
    small = torch.tensor([0.012, 0.012, 0.02], dtype=torch.float64)

    def top(centre: tuple[float, float], half: float, spacing: float) -> Tensor:
        """Points on the top face (z = 0.04) of an upright box of half-width ``half``."""
        grid = torch.arange(-half, half + 1e-9, spacing, dtype=torch.float64)
        x, y = torch.meshgrid(grid + centre[0], grid + centre[1], indexing="ij")
        return torch.stack([x.flatten(), y.flatten(), torch.full_like(x.flatten(), 0.04)], -1)

    big_points = top((0.0, 0.0), 0.03, 0.004)
    small_points = top((0.06, 0.0), 0.012, 0.003)
    far_points = top((0.0, 0.3), 0.012, 0.003)
    points = torch.cat([big_points, small_points, far_points])[None]
    segments = torch.cat([torch.full((len(p),), k) for k, p in
                          enumerate((big_points, small_points, far_points))])[None]  # fmt: skip
    prior = SceneBatch.from_list([SceneObjects(
        torch.stack([small, box]), torch.full((2, 2), 0.2, dtype=torch.float64),
        torch.tensor([[0.1, 0.0, 0.02], [0.0, 0.0, 0.02]], dtype=torch.float64),
        torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2, dtype=torch.float64))])  # fmt: skip
    claims = claim(surface_distances(points, prior), torch.ones(points.shape[:2], dtype=torch.bool))
    assert int((claims[0][segments[0] == 1] == 0).sum()) < 50  # too few claims to name it
    named = PriorSegmenter(LabelSegmenter(segments), prior, PRIOR_REACH, 50)
    keys = named(points.float(), torch.ones(points.shape[:2], dtype=torch.bool))[0]
    assert set(keys[segments[0] == 0].tolist()) == {1}  # the big box: prior slot 1
    assert set(keys[segments[0] == 1].tolist()) == {0}  # the small one: slot 0, by distance
    assert set(keys[segments[0] == 2].tolist()) == {2}  # 30 cm from both: a new object
