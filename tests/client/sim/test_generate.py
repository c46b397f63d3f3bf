"""The 20-scene run of the issue's "Must show" list: penetration, moved fraction, labels,
determinism, resuming, bad arguments, statistics and the sheet."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from sqpd.client.sim import dataset_format as fmt
from sqpd.client.sim.generate import GenerateConfig, generate
from sqpd.client.sim.objects import ObjectSpec, footprint_polygon, polygons_overlap
from sqpd.client.sim.push import tilt_angles
from sqpd.service.cli import main
from tests.helpers import assert_png

SEED = 7
VOXEL = 0.001


def _config(out: Path, workers: int) -> GenerateConfig:
    return GenerateConfig(
        out=out, seed=SEED, train=12, val=4, test=4, shard_size=5, workers=workers, progress=False
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 scenes (train 12, val 4, test 4), made once by two spawn-started workers."""
    out = tmp_path_factory.mktemp("push20")
    generate(_config(out, workers=2))
    return out


def _records(root: Path) -> dict[str, NDArray[Any]]:
    manifest = fmt.read_manifest(root)
    shards = [
        fmt.read_shard(root / s["file"]) for v in manifest["splits"].values() for s in v["shards"]
    ]
    return {k: np.concatenate([np.asarray(s[k]) for s in shards]) for k in fmt.RECORD_FIELDS}


def test_twenty_scenes_with_all_fields(run: Path) -> None:
    rec = _records(run)
    assert len(rec["status"]) == 20
    manifest = fmt.read_manifest(run)
    assert manifest["format"] == "sqpd-push"
    assert manifest["version"] == fmt.FORMAT_VERSION
    assert manifest["seed"] == SEED
    assert rec["cloud_before"].shape == (20, 2048, 3)
    assert rec["surface_points"].shape == (20, 4, 512, 3)
    # Objects split equally over 1..4 within each split.
    assert sorted(np.bincount(rec["n_objects"])[1:]) == [5, 5, 5, 5]
    boxes = rec["object_kind"] == 1
    np.testing.assert_allclose(rec["sq_size"][boxes], rec["object_dims"][boxes] / 2)
    np.testing.assert_allclose(rec["sq_exponents"][boxes], 0.2)
    cyl = rec["object_kind"] == 2
    np.testing.assert_allclose(rec["sq_exponents"][cyl], [[0.2, 1.0]] * int(cyl.sum()))
    np.testing.assert_allclose(rec["sq_size"][cyl][:, 2], rec["object_dims"][cyl][:, 2] / 2)


def test_pushes_move_an_object(run: Path) -> None:
    rec = _records(run)
    pushed = rec["status"] != 4
    fraction = float(rec["moved"][pushed].mean())
    print(
        f"moved fraction {fraction:.3f} of {int(pushed.sum())} pushes; statuses "
        f"{np.bincount(rec['status'], minlength=5).tolist()}"
    )
    assert fraction >= 0.9


def _near_objects(
    kind: NDArray[Any], dims: NDArray[Any], pos: NDArray[Any], quat: NDArray[Any], n: int
) -> NDArray[np.int64]:
    """Objects that come within 5 mm of another (only these can penetrate): footprint polygons
    for upright objects, bounding spheres for tilted ones."""
    specs = [
        ObjectSpec("box" if k == 1 else "cylinder", tuple(d), 0.4, 700.0)
        for k, d in zip(kind[:n], dims[:n], strict=True)
    ]
    tilted = tilt_angles(quat[:n]) > np.deg2rad(2.0)
    yaw = 2.0 * np.arctan2(quat[:n, 2], quat[:n, 3])
    polys = [footprint_polygon(s, pos[i, :2], float(yaw[i]), 0.0025) for i, s in enumerate(specs)]
    radius = np.array([np.linalg.norm(d) / 2.0 for d in dims[:n]])
    near: set[int] = set()
    for i in range(n):
        for j in range(i + 1, n):
            if tilted[i] or tilted[j]:
                close = np.linalg.norm(pos[i] - pos[j]) < radius[i] + radius[j] + 0.005
            else:
                close = polygons_overlap(polys[i], polys[j])
            if close:
                near.update((i, j))
    return np.array(sorted(near), dtype=np.int64)


def _max_depth(
    size: NDArray[Any], expo: NDArray[Any], pos: NDArray[Any], quat: NDArray[Any]
) -> float:
    torch = pytest.importorskip("torch")
    from sqpd.models.penetration import max_penetration_depth

    s, e, p, q = (
        torch.tensor(np.ascontiguousarray(x), dtype=torch.float64) for x in (size, expo, pos, quat)
    )
    return float(max_penetration_depth(s, e, p, q, VOXEL).max())


def test_penetration_check_is_not_vacuous() -> None:
    size = np.array([[0.02, 0.02, 0.02], [0.02, 0.02, 0.02]])
    expo = np.full((2, 2), 0.2)
    pos = np.array([[0.4, 0.0, 0.263], [0.435, 0.0, 0.263]])  # 5 mm overlap
    quat = np.array([[0.0, 0.0, 0.0, 1.0]] * 2)
    assert _max_depth(size, expo, pos, quat) > 0.003


def test_no_ground_truth_penetration_before_or_after(run: Path) -> None:
    rec = _records(run)
    worst, checked = 0.0, 0
    for r in range(len(rec["status"])):
        n = int(rec["n_objects"][r])
        for tag in ("before", "after"):
            pos, quat = rec[f"positions_{tag}"][r], rec[f"quaternions_{tag}"][r]
            near = _near_objects(rec["object_kind"][r], rec["object_dims"][r], pos, quat, n)
            if len(near) < 2:
                continue
            checked += 1
            depth = _max_depth(
                rec["sq_size"][r][near], rec["sq_exponents"][r][near], pos[near], quat[near]
            )
            worst = max(worst, depth)
    print(f"max ground-truth penetration {worst * 1000:.3f} mm over {checked} close states")
    assert worst <= 0.001


def _quat_matrix(q: NDArray[Any]) -> NDArray[Any]:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _signed_distance(local: NDArray[Any], kind: int, dims: NDArray[Any]) -> NDArray[Any]:
    """Exact signed distance (m) to a box (full extents) or cylinder ((r, r, h)), object frame."""
    if kind == 1:
        q = np.abs(local) - dims / 2
    else:
        q = np.stack(
            [np.linalg.norm(local[:, :2], axis=1) - dims[0], np.abs(local[:, 2]) - dims[2] / 2],
            axis=1,
        )
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.asarray(outside + np.minimum(q.max(axis=1), 0.0))


def test_labels_agree_with_the_objects_hit(run: Path) -> None:
    rec = _records(run)
    for r in range(len(rec["status"])):
        n = int(rec["n_objects"][r])
        for tag in ("before", "after"):
            pts, lab = rec[f"cloud_{tag}"][r].astype(np.float64), rec[f"labels_{tag}"][r]
            assert set(np.unique(lab)) <= set(range(1, n + 1)), "table removed, labels 1..n"
            for i in range(n):
                rot = _quat_matrix(rec[f"quaternions_{tag}"][r, i])
                local = (pts - rec[f"positions_{tag}"][r, i]) @ rot
                sd = _signed_distance(
                    local, int(rec["object_kind"][r, i]), rec["object_dims"][r, i]
                )
                own = lab == i + 1
                assert np.all(np.abs(sd[own]) < 2e-5), (
                    f"record {r} {tag}: object {i} points off its surface"
                )
                assert np.all(sd[~own] > -2e-5), f"record {r} {tag}: other points inside object {i}"


def test_same_seed_gives_identical_arrays(run: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate(_config(again, workers=1))
    a, b = fmt.read_manifest(run), fmt.read_manifest(again)
    for split in a["splits"]:
        assert [s["sha256"] for s in a["splits"][split]["shards"]] == [
            s["sha256"] for s in b["splits"][split]["shards"]
        ]
    ra, rb = _records(run), _records(again)
    for key in fmt.RECORD_FIELDS:
        np.testing.assert_array_equal(ra[key], rb[key], err_msg=key)


def test_other_seed_differs(tmp_path: Path) -> None:
    a = generate(
        GenerateConfig(out=tmp_path / "a", seed=1, train=2, val=0, test=0, progress=False)
    )[0]
    b = generate(
        GenerateConfig(out=tmp_path / "b", seed=2, train=2, val=0, test=0, progress=False)
    )[0]
    assert (
        a["splits"]["train"]["shards"][0]["sha256"] != b["splits"]["train"]["shards"][0]["sha256"]
    )


def test_resume_skips_complete_shards_and_remakes_broken_ones(run: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    manifest = fmt.read_manifest(run)
    shards = manifest["splits"]["train"]["shards"]
    (copy / shards[0]["file"]).unlink()
    (copy / shards[1]["file"]).write_bytes(b"broken")
    untouched = copy / shards[2]["file"]
    mtime = untouched.stat().st_mtime_ns
    _, cost = generate(_config(copy, workers=1))
    assert untouched.stat().st_mtime_ns == mtime
    assert cost.physics > 0
    again = fmt.read_manifest(copy)
    assert again["splits"] == manifest["splits"]


def test_resume_refuses_other_settings(run: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(run, copy)
    with pytest.raises(ValueError, match="other settings"):
        generate(GenerateConfig(out=copy, seed=SEED + 1, train=12, val=4, test=4, shard_size=5))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--objects", "0"], "object counts must be in 1..6"),
        (["--objects", "2,7"], "object counts must be in 1..6"),
        (["--train", "-1"], "--train must be >= 0"),
        (["--test", "-5"], "--test must be >= 0"),
        (["--workers", "0"], "workers must be >= 1"),
        (["--points", "0"], "--points must be >= 1"),
    ],
)
def test_bad_arguments_fail_clearly(
    extra: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["data", "generate", str(tmp_path / "out"), "--no-progress", *extra])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("sqpd data: error: ")
    assert message in err


def test_unwritable_folder_fails_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    rc = main(["data", "generate", str(blocker / "out"), "--train", "1", "--no-progress"])
    assert rc == 2
    assert "cannot write to output folder" in capsys.readouterr().err


def test_inspect_prints_statistics_and_writes_a_sheet(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sheet = tmp_path / "sheet.png"
    assert main(["data", "inspect", str(run), "--sheet", str(sheet), "--scenes", "3"]) == 0
    out = capsys.readouterr().out
    stats = json.loads(out[: out.rindex("}") + 1])
    assert stats["splits"]["train"]["records"] == 12
    assert_png(sheet)


def test_inspect_of_a_missing_dataset_fails_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "inspect", str(tmp_path)]) == 2
    assert "manifest.json not found" in capsys.readouterr().err


def test_scenes_of_more_than_four_objects_pad_to_their_count(tmp_path: Path) -> None:
    """Splits of up to 4 objects keep format 1's 4 slots (same bytes); 5 and 6 pad to 6."""

    generate(GenerateConfig(out=tmp_path, train=0, val=0, test=2, object_counts=(5, 6),
                            seed=3, progress=False))  # fmt: skip
    manifest = fmt.read_manifest(tmp_path)
    shard = fmt.read_shard(tmp_path / manifest["splits"]["test"]["shards"][0]["file"])
    assert np.asarray(shard["sq_size"]).shape[1:] == (6, 3)
    assert sorted(np.asarray(shard["n_objects"]).tolist()) == [5, 6]
    labels = np.asarray(shard["labels_before"])
    assert set(np.unique(labels[labels > 0]).tolist()) <= set(range(1, 7))


def test_fresh_sizes_are_continuous_within_the_official_ranges() -> None:
    from sqpd.client.sim.objects import (
        BOX_SIZES_CM,
        CYLINDER_SIZES_CM,
        FRESH_BOX_MAX_VOLUME_CM3,
        MaterialRanges,
        sample_object,
    )

    rng = np.random.default_rng(0)
    objects = [sample_object(rng, "fresh", MaterialRanges()) for _ in range(400)]
    boxes = np.array([o.dims for o in objects if o.kind == "box"]) * 100.0
    cylinders = np.array([o.dims for o in objects if o.kind == "cylinder"]) * 100.0
    assert 150 < len(boxes) < 250
    assert boxes.min() >= 2.0
    assert boxes.max() <= 19.0
    assert np.prod(boxes, axis=1).max() <= FRESH_BOX_MAX_VOLUME_CM3
    assert cylinders[:, 0].min() >= 2.0
    assert cylinders[:, 0].max() <= 4.4
    assert cylinders[:, 2].min() >= 3.0
    assert cylinders[:, 2].max() <= 20.0
    # Continuous draws: every size is new, none is on the official lists.
    listed = {tuple(sorted(b)) for s in BOX_SIZES_CM.values() for b in s}
    listed |= {(r, h) for s in CYLINDER_SIZES_CM.values() for r, h in s}
    drawn = [tuple(sorted(b)) for b in boxes] + [(c[0], c[2]) for c in cylinders]
    assert len(set(drawn)) == len(drawn)
    assert not set(drawn) & listed
    # Any face down: the tallest extent is the vertical one for about a third of the boxes.
    assert 0.2 < np.mean(boxes[:, 2] == boxes.max(axis=1)) < 0.5


def test_fresh_multi_push_training_split_and_unchanged_thesis_settings(tmp_path: Path) -> None:
    thesis = GenerateConfig(out=tmp_path / "t", progress=False).settings()
    assert "sizes" not in thesis  # old datasets still resume
    assert "train_pushes" not in thesis
    cfg = GenerateConfig(out=tmp_path / "f", seed=4, train=3, val=1, test=0, sizes="fresh",
                         train_pushes=2, object_counts=(1, 2), progress=False)  # fmt: skip
    assert cfg.settings()["sizes"] == "fresh"
    assert cfg.settings()["train_pushes"] == 2
    manifest, _ = generate(cfg)
    assert manifest["splits"]["train"]["size_set"] == "fresh"
    assert manifest["splits"]["train"]["records"] == 6
    assert manifest["splits"]["val"]["records"] == 1
    shard = fmt.read_shard(tmp_path / "f" / manifest["splits"]["train"]["shards"][0]["file"])
    assert np.asarray(shard["step"]).tolist() == [0, 1, 0, 1, 0, 1]
    with pytest.raises(ValueError, match="sizes must be"):
        GenerateConfig(out=tmp_path, sizes="other")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="--train-pushes"):
        GenerateConfig(out=tmp_path, train_pushes=0)
