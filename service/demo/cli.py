"""``sqpd demo``: live MuJoCo pushes predicted through the service, or repulsion alone.

torch, mujoco and the service are imported only when the command runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _run_demo(args: argparse.Namespace) -> int:
    if args.repulsion_only:
        from sqpd.service.demo.repulsion_only import run_repulsion_demo

        return run_repulsion_demo(
            scenes=args.scenes, objects=args.objects, seed=args.seed, out=args.json
        )
    from sqpd.client.http import SqpdError
    from sqpd.service.demo.rerun import MissingExtraError
    from sqpd.service.demo.run import DemoOptions, run_gt_demo
    from sqpd.service.inprocess import ServiceStartError

    options = DemoOptions(
        scenes=args.scenes, seed=args.seed,
        models=Path(args.models) if args.models is not None else None,
        out_dir=Path(args.out), json_path=Path(args.json) if args.json is not None else None,
        rerun_path=Path(args.rerun) if args.rerun is not None else None,
        url=args.url, token=args.token or os.environ.get("SQPD_AUTH_TOKEN") or None,
        zenoh_connect=tuple(args.zenoh_connect or ()),
        zenoh_mode=args.zenoh_mode, zenoh_prefix=args.zenoh_prefix,
    )  # fmt: skip
    try:
        if args.task is not None:
            from sqpd.service.demo.plan_demo import run_plan_demo

            return run_plan_demo(options, args.task, args.objects, args.plan_candidates)
        return run_gt_demo(options)
    except SqpdError as exc:
        service = args.url or ", ".join(args.zenoh_connect or ()) or "the in-process service"
        print(f"sqpd demo: error from {service}: {exc}", file=sys.stderr)
    except (MissingExtraError, ServiceStartError) as exc:
        print(f"sqpd demo: error: {exc}", file=sys.stderr)
    return 2


def add_demo_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``demo`` to the ``sqpd`` sub-commands."""
    demo = sub.add_parser(
        "demo",
        help="predict live MuJoCo pushes through the service (in-process on the bundled models, "
        "or --url / --zenoh-connect), with and without repulsion; a table and a PNG per scene",
        description="Simulate pushes in MuJoCo, predict them through the service (GT path), "
        "print position error, orientation error and penetration ratio without and with "
        "repulsion against the simulated truth, and write one PNG per scene (four views from "
        "above: before, predicted without repulsion, predicted with repulsion, truth). Each "
        "push is chosen among seeded candidates so that the pushed object mostly meets a "
        "neighbour; the table marks rows worse than leaving every object in place.",
    )
    demo.add_argument("--scenes", type=int, default=24, help="number of scenes")
    demo.add_argument("--seed", type=int, default=0, help="seed of the simulated scenes")
    demo.add_argument(
        "--models", default=None, metavar="DIR",
        help="models folder of the in-process service (default: the bundled models)",
    )  # fmt: skip
    demo.add_argument(
        "--out", default="sqpd_demo", metavar="DIR",
        help="folder for the PNGs sqpd_demo_scene_NNN.png, created when missing",
    )  # fmt: skip
    demo.add_argument(
        "--json", default=None, metavar="FILE", help="also write the table as JSON (default: no)"
    )
    demo.add_argument(
        "--rerun", default=None, metavar="FILE.rrd",
        help="also write clouds, shapes and poses for the rerun viewer (extra 'viz'; default: "
        "no)",
    )  # fmt: skip
    where = demo.add_mutually_exclusive_group()
    where.add_argument(
        "--url", default=None,
        help="a running service over HTTP (default: a service in this process on --models)",
    )  # fmt: skip
    where.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
        help="a running service over Zenoh, e.g. tcp/127.0.0.1:7447; repeatable (default: "
        "none, HTTP)",
    )  # fmt: skip
    demo.add_argument(
        "--token", default=None, help="bearer token for --url (default: $SQPD_AUTH_TOKEN, if set)"
    )
    demo.add_argument(
        "--zenoh-mode", choices=("peer", "client"), default="peer",
        help="peer: connect to the service's listener; client: to a router",
    )  # fmt: skip
    demo.add_argument("--zenoh-prefix", default="sqpd/v1", help="the service's Zenoh key prefix")
    demo.add_argument(
        "--repulsion-only", action="store_true",
        help="repulse random penetrating scenes instead (no network, no simulator, no service)",
    )  # fmt: skip
    demo.add_argument(
        "--objects", type=int, default=4, help="objects per scene (repulsion-only, --task)"
    )
    demo.add_argument(
        "--task", choices=("singulate", "move"), default=None,
        help="instead: one closed-loop planning episode through the service's plan, a PNG "
        "per push (sqpd_plan_TASK_step_NN.png in --out); default: none (the prediction demo)",
    )  # fmt: skip
    demo.add_argument(
        "--plan-candidates", type=int, default=300, help="candidates per decision (--task)"
    )
    demo.set_defaults(handler=_run_demo)
