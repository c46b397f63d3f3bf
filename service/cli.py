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
from sqpd.models.cli import add_models_commands
from sqpd.models.evaluation.cli import add_eval_commands
from sqpd.models.training.cli import add_train_commands
from sqpd.service.demo.cli import add_demo_commands

Handler = Callable[[argparse.Namespace], int]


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
    add_demo_commands(sub)
    add_data_commands(sub)
    add_models_commands(sub)
    _add_serve(sub)
    add_train_commands(sub)
    add_eval_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    arguments = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(arguments)
    args.argv = arguments
    handler: Handler = args.handler
    try:
        return handler(args)
    except (ValueError, FileNotFoundError, PermissionError) as exc:
        print(f"sqpd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
