"""DGCNN backbone, segmentation and recognition networks, their losses and checkpoints."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import pytest
import torch
from torch import Tensor

from sqpd.models.checkpoints import (
    load_recognition,
    load_segmentation,
    read_sidecar,
    save_point_network,
)
from sqpd.models.geometry import sample_surface
from sqpd.models.nets.dgcnn import (
    DGCNN_SMALL,
    DgcnnBackbone,
    DgcnnConfig,
    EdgeConv,
    knn_indices,
)
from sqpd.models.nets.recognition import (
    RecognitionConfig,
    RecognitionNetwork,
    recognition_loss,
)
from sqpd.models.nets.segmentation import (
    SegmentationConfig,
    SegmentationNetwork,
    hungarian_segmentation_loss,
    match_labels,
)
from sqpd.models.poses import quaternion_to_matrix, transform_points

TINY = DgcnnConfig(k=8, edge_dims=(16, 16, 32), global_dim=64)


def tiny_segmentation(max_objects: int = 3) -> SegmentationNetwork:
    torch.manual_seed(0)
    return SegmentationNetwork(
        SegmentationConfig(backbone=TINY, head_dims=(64, 32), max_objects=max_objects)
    )


def tiny_recognition() -> RecognitionNetwork:
    torch.manual_seed(0)
    return RecognitionNetwork(RecognitionConfig(backbone=TINY, head_dims=(64, 32)))


def box_surface(half: tuple[float, float, float], count: int, seed: int) -> Tensor:
    generator = torch.Generator().manual_seed(seed)
    size = torch.tensor(half, dtype=torch.float64)
    return sample_surface(size, torch.tensor([0.2, 0.2], dtype=torch.float64), count, generator)


def random_quaternion(count: int, generator: torch.Generator) -> Tensor:
    q = torch.randn(count, 4, generator=generator, dtype=torch.float64)
    unit: Tensor = q / q.norm(dim=-1, keepdim=True)
    return unit


def two_box_scenes(scenes: int, per_box: int) -> tuple[Tensor, Tensor]:
    """(scenes, 2·per_box, 3) clouds of two boxes side by side (m) and labels 0/1, shuffled."""
    generator = torch.Generator().manual_seed(1)
    clouds, labels = [], []
    for s in range(scenes):
        a = box_surface((0.03, 0.02, 0.04), per_box, 10 + s) + torch.tensor([-0.05, 0.0, 0.04])
        b = box_surface((0.02, 0.04, 0.03), per_box, 50 + s) + torch.tensor([0.05, 0.01, 0.03])
        order = torch.randperm(2 * per_box, generator=generator)
        clouds.append(torch.cat((a, b))[order])
        labels.append(torch.cat((torch.zeros(per_box), torch.ones(per_box))).long()[order])
    return torch.stack(clouds).float(), torch.stack(labels)


def textbook_edgeconv(conv: EdgeConv, x: Tensor, index: Tensor) -> Tensor:
    """max_j LeakyReLU(W [x_i, x_j − x_i]) built from the (B, N, k, 2C) edge tensor."""
    b = x.shape[0]
    neighbours = torch.stack([x[i][index[i]] for i in range(b)])  # (B, N, k, C)
    centre = x.unsqueeze(2).expand_as(neighbours)
    edges = torch.cat((centre, neighbours - centre), dim=-1)
    return torch.nn.functional.leaky_relu(edges @ conv.weight.T, conv.negative_slope).amax(2)


# --------------------------------------------------------------------------- backbone


def test_project_then_gather_matches_textbook_edgeconv() -> None:
    torch.manual_seed(0)
    conv = EdgeConv(5, 7, 0.2).double()
    x = torch.randn(2, 40, 5, dtype=torch.float64)
    index = knn_indices(x, 6)
    assert torch.allclose(conv(x, index), textbook_edgeconv(conv, x, index), atol=1e-12)
    # Every point is its own nearest neighbour.
    assert bool((index == torch.arange(40).view(1, 40, 1)).any(-1).all())


def test_backbone_shapes_presets_and_padding_mask() -> None:
    torch.manual_seed(0)
    backbone = DgcnnBackbone(TINY).double()
    x = torch.randn(2, 100, 3, dtype=torch.float64)
    local, global_feature = backbone(x)
    assert local.shape == (2, 100, 64)
    assert global_feature.shape == (2, 64)
    assert DgcnnConfig().local_dim == 512
    assert DgcnnConfig().global_dim == 1024
    assert DGCNN_SMALL.k == 10
    assert DGCNN_SMALL.local_dim == 256
    # Padding with far-away garbage under a mask changes nothing for the real points.
    padded = torch.cat((x, 5.0 + torch.randn(2, 30, 3, dtype=torch.float64)), dim=1)
    mask = torch.arange(130).unsqueeze(0).expand(2, -1) < 100
    local_p, global_p = backbone(padded, mask)
    assert torch.allclose(local_p[:, :100], local, atol=1e-10)
    assert torch.allclose(global_p, global_feature, atol=1e-10)
    assert bool((local_p[:, 100:] == 0).all())
    # Fewer points than k works (k is clamped).
    assert backbone(x[:, :5])[1].shape == (2, 64)


def test_shape_errors_name_the_argument() -> None:
    backbone = DgcnnBackbone(TINY)
    with pytest.raises(ValueError, match="points"):
        backbone(torch.zeros(2, 10, 4))
    with pytest.raises(ValueError, match="mask"):
        backbone(torch.zeros(2, 10, 3), torch.ones(2, 9, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask"):
        backbone(torch.zeros(1, 10, 3), torch.zeros(1, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="labels"):
        hungarian_segmentation_loss(torch.full((1, 4, 2), 0.5), torch.zeros(1, 5).long())
    with pytest.raises(ValueError, match="counts"):
        hungarian_segmentation_loss(
            torch.full((1, 4, 2), 0.5), torch.zeros(1, 4).long(), torch.tensor([3])
        )
    with pytest.raises(ValueError, match="surface_points"):
        recognition_loss(
            torch.ones(2, 3), torch.ones(2, 2), torch.zeros(2, 3), torch.ones(2, 4),
            torch.zeros(2, 5, 2),
        )  # fmt: skip
    with pytest.raises(ValueError, match="k must"):
        DgcnnConfig(k=0)
    with pytest.raises(ValueError, match="size_bounds"):
        RecognitionConfig(size_bounds=(0.5, 0.1))


def test_permutation_invariance_and_equivariance() -> None:
    generator = torch.Generator().manual_seed(3)
    x = torch.randn(2, 96, 3, generator=generator, dtype=torch.float64) * 0.05
    perm = torch.randperm(96, generator=generator)
    backbone = DgcnnBackbone(TINY).double()
    local, global_feature = backbone(x)
    local_p, global_p = backbone(x[:, perm])
    assert torch.allclose(global_p, global_feature, atol=1e-5)
    assert torch.allclose(local_p, local[:, perm], atol=1e-5)
    seg = tiny_segmentation().double()
    assert torch.allclose(seg(x[:, perm]), seg(x)[:, perm], atol=1e-5)
    rec = tiny_recognition().double()
    out, out_p = rec(x), rec(x[:, perm])
    for name in ("size", "exponents", "position", "quaternion"):
        assert torch.allclose(getattr(out_p, name), getattr(out, name), atol=1e-5), name


# --------------------------------------------------------------------------- segmentation


def test_segmentation_output_is_a_distribution_and_translation_invariant() -> None:
    net = tiny_segmentation(max_objects=4).double()
    clouds, _ = two_box_scenes(2, 64)
    clouds = clouds.double()
    probabilities = net(clouds)
    assert probabilities.shape == (2, 128, 4)
    assert torch.allclose(probabilities.sum(-1), torch.ones(2, 128, dtype=torch.float64))
    moved = net(clouds + torch.tensor([0.4, -0.2, 0.7], dtype=torch.float64))
    assert torch.allclose(moved, probabilities, atol=1e-8)


def random_segmentation_case(seed: int) -> tuple[Tensor, Tensor, Tensor]:
    generator = torch.Generator().manual_seed(seed)
    counts = torch.tensor([2, 3, 4])
    n, k = 60, 4
    labels = torch.stack(
        [torch.randint(0, int(c), (n,), generator=generator) for c in counts.tolist()]
    )
    labels[torch.rand(3, n, generator=generator) < 0.2] = -1  # ignored (table) points
    logits = torch.randn(3, n, k, generator=generator, dtype=torch.float64)
    return torch.softmax(logits, -1), labels, counts


def relabel(labels: Tensor, counts: Tensor, seed: int) -> Tensor:
    generator = torch.Generator().manual_seed(seed)
    out = labels.clone()
    for b, c in enumerate(counts.tolist()):
        mapping = torch.randperm(c, generator=generator)
        keep = labels[b] >= 0
        out[b, keep] = mapping[labels[b, keep]]
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hungarian_loss_and_iou_invariant_to_label_ids(seed: int) -> None:
    probabilities, labels, counts = random_segmentation_case(seed)
    relabelled = relabel(labels, counts, seed + 100)
    loss = hungarian_segmentation_loss(probabilities, labels, counts)
    assert torch.allclose(hungarian_segmentation_loss(probabilities, relabelled, counts), loss)
    for hard in (True, False):
        iou = match_labels(probabilities, labels, counts, hard=hard).mean_iou
        iou_r = match_labels(probabilities, relabelled, counts, hard=hard).mean_iou
        assert torch.allclose(iou, iou_r)


def bce_with_permutation(probabilities: Tensor, labels: Tensor, order: list[int]) -> float:
    """Eq. 2.3.6 for one scene with channel ``order[k]`` assigned to column k."""
    p = probabilities[:, order].clamp(1e-7, 1 - 1e-7)
    valid = labels >= 0
    y = torch.nn.functional.one_hot(labels.clamp_min(0), p.shape[-1]).to(p.dtype)
    bce = -(y * p.log() + (1 - y) * (1 - p).log()).sum(-1)
    return float(bce[valid].mean())


def test_hungarian_loss_is_minimal_at_the_right_assignment() -> None:
    generator = torch.Generator().manual_seed(7)
    n, k = 80, 4
    labels = torch.randint(0, 3, (1, n), generator=generator)
    labels[0, :10] = -1
    truth = [2, 0, 3, 1]  # object k is predicted in channel truth[k] (channel 1 unused)
    channel = torch.tensor(truth)[labels.clamp_min(0)]
    logits = 4.0 * torch.nn.functional.one_hot(channel, k).double()
    logits = logits + 0.5 * torch.randn(1, n, k, generator=generator, dtype=torch.float64)
    probabilities = torch.softmax(logits, -1)
    counts = torch.tensor([3])
    match = match_labels(probabilities, labels, counts)
    assert match.permutation[0].tolist() == truth
    assert torch.allclose(match.mean_iou, torch.ones(1, dtype=torch.float64))
    loss = float(hungarian_segmentation_loss(probabilities, labels, counts))
    assert loss == pytest.approx(bce_with_permutation(probabilities[0], labels[0], truth))
    others = [
        bce_with_permutation(probabilities[0], labels[0], list(order))
        for order in itertools.permutations(range(k))
        if list(order[:3]) != truth[:3]
    ]
    assert loss < min(others)


def test_segmentation_training_lowers_the_loss() -> None:
    net = tiny_segmentation(max_objects=3)
    clouds, labels = two_box_scenes(4, 48)
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = hungarian_segmentation_loss(net(clouds), labels)
        optimiser.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimiser.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.8 * losses[0]


# --------------------------------------------------------------------------- recognition


def test_recognition_outputs_obey_their_bounds() -> None:
    net = tiny_recognition()
    generator = torch.Generator().manual_seed(4)
    clouds = torch.randn(6, 64, 3, generator=generator) * torch.logspace(-2, 1, 6).view(6, 1, 1)
    with torch.no_grad():
        out = net(clouds)
    assert out.size.shape == (6, 3)
    assert out.exponents.shape == (6, 2)
    assert out.position.shape == (6, 3)
    assert out.quaternion.shape == (6, 4)
    assert bool((out.exponents >= 0.2).all())
    assert bool((out.exponents <= 1.7).all())
    unit = out.size / out.scale.unsqueeze(1)
    assert bool((unit >= 0.03 - 1e-6).all())
    assert bool((unit <= 0.53 + 1e-6).all())
    assert torch.allclose(out.quaternion.norm(dim=-1), torch.ones(6), atol=1e-6)
    assert bool((out.quaternion[:, 3] >= 0).all())
    # Translation equivariance of the position (the cloud is centred on its mean).
    shift = torch.tensor([0.3, -0.1, 0.2])
    with torch.no_grad():
        moved = net(clouds + shift)
    assert torch.allclose(moved.position, out.position + shift, atol=1e-5)
    assert torch.allclose(moved.size, out.size, atol=1e-6)


def test_recognition_loss_is_zero_for_the_true_parameters() -> None:
    generator = torch.Generator().manual_seed(5)
    sizes = torch.tensor([[0.03, 0.02, 0.04], [0.02, 0.02, 0.05]], dtype=torch.float64)
    exponents = torch.tensor([[0.2, 0.2], [0.2, 1.0]], dtype=torch.float64)
    local = torch.stack([sample_surface(sizes[i], exponents[i], 200, generator) for i in range(2)])
    quaternion = random_quaternion(2, generator)
    position = torch.randn(2, 3, generator=generator, dtype=torch.float64) * 0.2
    world = transform_points(quaternion_to_matrix(quaternion), position, local)
    loss = recognition_loss(sizes, exponents, position, quaternion, world)
    assert float(loss) < 1e-12
    wrong = recognition_loss(sizes * 1.2, exponents, position, quaternion, world)
    assert float(wrong) > 1e-6


def test_recognition_training_lowers_the_loss() -> None:
    net = tiny_recognition()
    generator = torch.Generator().manual_seed(6)
    halves = [(0.03, 0.02, 0.04), (0.02, 0.04, 0.03), (0.05, 0.03, 0.015), (0.02, 0.02, 0.02)]
    surfaces = torch.stack([box_surface(h, 96, i) for i, h in enumerate(halves)])
    quaternion = random_quaternion(4, generator)
    position = torch.randn(4, 3, generator=generator, dtype=torch.float64) * 0.1
    world = transform_points(quaternion_to_matrix(quaternion), position, surfaces).float()
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        out = net(world)
        loss = recognition_loss(
            out.size, out.exponents, out.position, out.quaternion, world, length_unit=out.scale
        )
        optimiser.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimiser.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.8 * losses[0]


# --------------------------------------------------------------------------- checkpoints


def test_config_round_trip() -> None:
    for config in (SegmentationConfig(), SegmentationConfig.small(max_objects=5)):
        assert SegmentationConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    for rconfig in (RecognitionConfig(), RecognitionConfig.small()):
        assert RecognitionConfig.from_dict(json.loads(json.dumps(rconfig.to_dict()))) == rconfig
    with pytest.raises(ValueError, match="unknown"):
        SegmentationConfig.from_dict({"widths": [1]})


def test_checkpoint_round_trip_is_bit_exact(tmp_path: Path) -> None:
    seg, rec = tiny_segmentation(), tiny_recognition()
    save_point_network(tmp_path / "seg", seg, data_seed=3, command="test", metrics={"iou": 0.5})
    save_point_network(tmp_path / "rec", rec)
    seg2, rec2 = load_segmentation(tmp_path / "seg"), load_recognition(tmp_path / "rec.json")
    for a, b in ((seg, seg2), (rec, rec2)):
        state, loaded = a.state_dict(), b.state_dict()
        assert state.keys() == loaded.keys()
        assert all(torch.equal(state[key], loaded[key]) for key in state)
        assert b.config == a.config
    sidecar = read_sidecar(tmp_path / "seg")
    assert sidecar["kind"] == "segmentation"
    assert sidecar["architecture"]["class"] == "SegmentationNetwork"
    assert sidecar["architecture"]["config"] == seg.config.to_dict()
    assert sidecar["data"]["seed"] == 3
    assert sidecar["metrics"] == {"iou": 0.5}
    assert read_sidecar(tmp_path / "rec")["architecture"]["config"] == rec.config.to_dict()
    clouds, _ = two_box_scenes(1, 32)
    with torch.no_grad():
        assert torch.equal(seg.eval()(clouds), seg2(clouds))
        assert torch.equal(rec.eval()(clouds).position, rec2(clouds).position)
    with pytest.raises(ValueError, match="kind"):
        load_recognition(tmp_path / "seg")
