"""The ``sqpd`` command line.

Sub-commands import their heavy dependencies (torch, mujoco, fastapi) only when they run, so
``sqpd data ...`` works on an install without torch.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from sqpd import __version__
from sqpd.client.sim.cli import add_data_commands

Handler = Callable[[argparse.Namespace], int]


def _run_repulse_demo(args: argparse.Namespace) -> int:
    from sqpd.models.demo import run_repulsion_demo

    return run_repulsion_demo(
        scenes=args.scenes, objects=args.objects, seed=args.seed, out=args.out
    )


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = sub.add_parser(
        "demo", help="repulse random penetrating scenes and print the penetration before/after"
    )
    demo.add_argument("--scenes", type=int, default=64, help="number of random scenes")
    demo.add_argument("--objects", type=int, default=4, help="objects per scene (2..16)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default=None, help="optional JSON file for the per-scene results")
    demo.set_defaults(handler=_run_repulse_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqpd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"sqpd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    add_data_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except (ValueError, FileNotFoundError, PermissionError) as exc:
        print(f"sqpd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
