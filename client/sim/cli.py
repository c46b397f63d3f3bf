"""``sqpd data generate`` and ``sqpd data inspect`` (mujoco is imported only when they run)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _counts(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from exc
    return values


def _gap_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected LO,HI in metres, got {text!r}") from exc
    return lo, hi


def _run_generate(args: argparse.Namespace) -> int:
    from sqpd.client.sim.camera import CloudConfig, official_camera
    from sqpd.client.sim.episode import SceneConfig
    from sqpd.client.sim.generate import GenerateConfig, generate
    from sqpd.client.sim.task import PlacementConfig

    if args.points < 1:
        raise ValueError(f"--points must be >= 1, got {args.points}")
    if args.width < 16 or args.height < 16:
        raise ValueError(
            f"camera resolution must be at least 16 x 16, got {args.width} x {args.height}"
        )
    if args.depth_noise < 0 or not 0 <= args.dropout < 1:
        raise ValueError("--depth-noise must be >= 0 and --dropout in [0, 1)")
    placement = PlacementConfig(contact_gap=args.contact_gap if args.packed else None)
    scene = SceneConfig(
        n_objects=1,
        placement=placement,
        cloud=CloudConfig(
            n_points=args.points, depth_noise_std=args.depth_noise, dropout=args.dropout
        ),
        cameras=(official_camera(args.width, args.height),),
    )
    cfg = GenerateConfig(
        out=Path(args.out),
        seed=args.seed,
        train=args.train,
        val=args.val,
        test=args.test,
        sequences=args.sequences,
        sequence_length=args.sequence_length,
        object_counts=args.objects,
        shard_size=args.shard_size,
        workers=args.workers,
        progress=not args.no_progress,
        scene=scene,
        sizes=args.sizes,
        train_pushes=args.train_pushes,
        engine=args.engine,
    )
    t = time.perf_counter()
    if args.ray is not None:
        from sqpd.client.sim.ray_generate import generate_on_ray

        manifest, cost = generate_on_ray(cfg, args.ray)
    else:
        manifest, cost = generate(cfg)
    wall = time.perf_counter() - t
    records = {k: v["records"] for k, v in manifest["splits"].items()}
    print(
        f"wrote {args.out}: records {records} in {wall:.1f} s "
        f"(this run: physics {cost.physics:.1f} s, camera {cost.camera:.1f} s, "
        f"writing {cost.writing:.1f} s of worker time)"
    )
    return 0


def _run_inspect(args: argparse.Namespace) -> int:
    from sqpd.client.sim.inspect import contact_sheet, dataset_statistics

    stats = dataset_statistics(Path(args.root))
    print(json.dumps(stats, indent=1))
    if args.sheet:
        split = args.split or next(iter(stats["splits"]))
        print(f"sheet: {contact_sheet(Path(args.root), split, Path(args.sheet), args.scenes)}")
    return 0


def add_data_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``data generate``, ``data inspect`` and ``data verify`` to the ``sqpd`` parser."""
    from sqpd.client.dataset_integrity import add_verify_command

    data = sub.add_parser("data", help="make and inspect the simulated pushing dataset")
    cmds = data.add_subparsers(dest="data_command", required=True)
    gen = cmds.add_parser("generate", help="simulate pushes and write a sharded dataset")
    gen.add_argument("out", help="output folder (created; an unfinished one is resumed)")
    gen.add_argument("--train", type=int, default=12000, help="training scenes")
    gen.add_argument("--val", type=int, default=1200, help="validation scenes")
    gen.add_argument("--test", type=int, default=1200, help="test scenes")
    gen.add_argument(
        "--sequences",
        type=int,
        default=0,
        help="extra scenes with several consecutive pushes (multi-step evaluation)",
    )
    gen.add_argument("--sequence-length", type=int, default=5, help="pushes per sequence scene")
    gen.add_argument(
        "--objects",
        type=_counts,
        default=(1, 2, 3, 4),
        help="object counts, split equally over the scenes (default 1,2,3,4)",
    )
    gen.add_argument(
        "--sizes",
        choices=("thesis", "fresh"),
        default="thesis",
        help="thesis: train on the official 'known' size lists, validate and test on 'unknown'; "
        "fresh: every split's sizes drawn continuously over the lists' ranges (default thesis)",
    )
    gen.add_argument(
        "--train-pushes",
        type=int,
        default=1,
        help="consecutive pushes per training scene (default 1, as the thesis)",
    )
    gen.add_argument(
        "--engine",
        choices=("mujoco", "pybullet"),
        default="mujoco",
        help="physics engine (pybullet: the second-engine test data; needs the 'bullet' extra)",
    )
    gen.add_argument(
        "--packed",
        action="store_true",
        help="place the objects in contact (each against one placed before, at a gap drawn "
        "from --contact-gap) instead of at least 5 mm apart",
    )
    gen.add_argument(
        "--contact-gap",
        type=_gap_range,
        default=(0.0, 0.002),
        metavar="LO,HI",
        help="gap range of --packed placements, metres (default 0,0.002)",
    )
    gen.add_argument(
        "--seed", type=int, default=0, help="dataset seed (each scene derives its own)"
    )
    gen.add_argument("--workers", type=int, default=1, help="worker processes")
    gen.add_argument(
        "--ray", default=None, metavar="ADDRESS",
        help="simulate the scenes as Ray tasks (extra 'ray'): local (a cluster in this "
        "process), auto or HOST:PORT; the same shards as a local run (--workers is unused; "
        "default: local processes)",
    )  # fmt: skip
    gen.add_argument("--shard-size", type=int, default=100, help="scenes per shard file")
    gen.add_argument("--points", type=int, default=2048, help="points per cloud")
    gen.add_argument("--width", type=int, default=640, help="camera image width (px)")
    gen.add_argument("--height", type=int, default=480, help="camera image height (px)")
    gen.add_argument("--depth-noise", type=float, default=0.0, help="depth noise std (m)")
    gen.add_argument("--dropout", type=float, default=0.0, help="fraction of rays lost")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.set_defaults(handler=_run_generate)
    ins = cmds.add_parser("inspect", help="statistics and a PNG sheet of scenes from above")
    ins.add_argument("root", help="dataset folder")
    ins.add_argument("--sheet", default=None, help="write a PNG sheet here (default: no sheet)")
    ins.add_argument("--split", default=None, help="split shown on the sheet (default: the first)")
    ins.add_argument("--scenes", type=int, default=8, help="rows of the sheet")
    ins.set_defaults(handler=_run_inspect)
    add_verify_command(cmds)
