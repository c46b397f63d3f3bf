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


def _run_import_official(args: argparse.Namespace) -> int:
    import shlex

    from sqpd.models.official_import import import_official

    command = shlex.join(["sqpd", "models", "import-official", str(args.path), "--out", args.out])
    tensors, sidecar = import_official(args.path, args.out, name=args.name, command=command)
    print(f"wrote {tensors} and {sidecar}")
    return 0


def _add_models(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    models = sub.add_parser("models", help="manage model checkpoints")
    models_sub = models.add_subparsers(dest="models_command", required=True)
    imp = models_sub.add_parser(
        "import-official",
        help="convert the released SQPD-Net 2D motion checkpoint (.pkl) into our format",
    )
    imp.add_argument("path", help="official motion_2d_model_best.pkl (read weights-only)")
    imp.add_argument("--out", required=True, help="folder for NAME.safetensors + NAME.json")
    imp.add_argument("--name", default="dynamics", help="checkpoint name (default: dynamics)")
    imp.set_defaults(handler=_run_import_official)


def _run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from sqpd.service.app import create_app
    from sqpd.service.settings import Settings

    flags = {
        "host": args.host,
        "port": args.port,
        "models_dir": args.models,
        "zenoh_mode": args.zenoh_mode,
        "zenoh_listen": args.zenoh_listen,
        "zenoh_connect": args.zenoh_connect,
        "zenoh_prefix": args.zenoh_prefix,
        "max_batch_size": args.max_batch_size,
        "max_delay_ms": args.max_delay_ms,
        "torch_threads": args.torch_threads,
    }
    overrides: dict[str, object] = {k: v for k, v in flags.items() if v is not None}
    if args.no_zenoh:
        overrides["zenoh_enabled"] = False
    settings = Settings(**overrides)  # type: ignore[arg-type]
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        access_log=False,
    )
    return 0


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = sub.add_parser(
        "serve",
        help="serve predict/repulse/recognize/rollout over HTTP and Zenoh (settings: SQPD_*)",
    )
    serve.add_argument("--host", default=None, help="HTTP bind address (SQPD_HOST)")
    serve.add_argument("--port", type=int, default=None, help="HTTP port (SQPD_PORT)")
    serve.add_argument("--models", default=None, metavar="DIR", help="checkpoint folder")
    serve.add_argument("--zenoh-mode", choices=("peer", "client"), default=None)
    serve.add_argument(
        "--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh listen endpoint, repeatable (peer mode; default tcp/127.0.0.1:7447)",
    )  # fmt: skip
    serve.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh connect endpoint, repeatable (the router in client mode)",
    )  # fmt: skip
    serve.add_argument("--zenoh-prefix", default=None, help="key prefix (default sqpd/v1)")
    serve.add_argument("--no-zenoh", action="store_true", help="HTTP only")
    serve.add_argument("--max-batch-size", type=int, default=None)
    serve.add_argument("--max-delay-ms", type=float, default=None)
    serve.add_argument("--torch-threads", type=int, default=None)
    serve.add_argument("--log-level", default="info")
    serve.set_defaults(handler=_run_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqpd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"sqpd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    add_data_commands(sub)
    _add_models(sub)
    _add_serve(sub)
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
