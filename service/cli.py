"""The ``sqpd`` command line.

Sub-commands import their heavy dependencies (torch, mujoco, fastapi) only when they run, so
``sqpd data ...`` works on an install without torch. Every sub-command's help shows each flag's
default, and a mistyped flag is answered with that sub-command's usage.

``sqpd serve`` checks what it can before it starts (the settings, the models folder, the HTTP
port, the Zenoh session) and stops at the first problem with one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import socket
import sys
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from sqpd import __version__
from sqpd.client.sim.cli import add_data_commands
from sqpd.models.cli import add_models_commands
from sqpd.models.evaluation.cli import add_eval_commands
from sqpd.models.training.cli import add_train_commands
from sqpd.service.demo.cli import add_demo_commands

if TYPE_CHECKING:
    from sqpd.service.settings import Settings

Handler = Callable[[argparse.Namespace], int]
log = logging.getLogger("sqpd.service.cli")  # also when run as __main__

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")
LOG_FORMATS = ("plain", "json")
#: The segmenters a request may name (``sqpd.client.schema.SegmenterName``).
SEGMENTERS = ("euclidean", "learned", "refined", "contact")


class StartError(Exception):
    """``sqpd serve`` cannot start; the message says why and which flag changes it."""


# ------------------------------------------------------------------------------ parsers


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's help ends with its default, unless the help names it already or there is
    none to show (a switch, or None: the help then says what happens without the option)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if "default" in text or default is None or isinstance(default, bool):
            return text
        if default == argparse.SUPPRESS or not action.option_strings:
            return text
        return super()._get_help_string(action)


class CommandParser(argparse.ArgumentParser):
    """The parser of a sub-command: its help shows the defaults (:class:`HelpFormatter`), and it
    reports the arguments it does not know with its own usage (argparse leaves them to the
    top-level parser, whose usage does not show the sub-command's flags)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        parsed, extras = super().parse_known_args(args, namespace)
        if extras:
            message = f"unrecognized arguments: {' '.join(extras)}"
            if not self.exit_on_error:  # as argparse's own errors with exit_on_error=False
                raise argparse.ArgumentError(None, message)
            self.error(message)  # this parser's usage and message, exit 2
        return parsed, extras


# ------------------------------------------------------------------------------ logging


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``time`` (ISO 8601, UTC), ``level``, ``logger``, ``message``
    (and ``exception`` with the traceback, when there is one)."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, ensure_ascii=False)


def configure_logging(level: str, form: str) -> None:
    """Send the ``sqpd`` and ``uvicorn`` loggers to stderr at ``level``, as ``form`` lines
    (``plain``: time, level, logger, message; ``json``: :class:`JsonFormatter`)."""
    handler = logging.StreamHandler(sys.stderr)
    plain = logging.Formatter("%(asctime)s %(levelname)-8s %(name)s: %(message)s")
    handler.setFormatter(JsonFormatter() if form == "json" else plain)
    for name in ("sqpd", "uvicorn"):
        logger = logging.getLogger(name)
        logger.handlers = [handler]
        logger.setLevel(level.upper())
        logger.propagate = False


# ------------------------------------------------------------------------- serve: checks


def serve_settings(args: argparse.Namespace) -> Settings:
    """The settings: the environment (``SQPD_*``) with the flags given on top."""
    from pydantic import ValidationError

    from sqpd.service.settings import Settings

    given = {f: getattr(args, f) for f in Settings.model_fields if hasattr(args, f)}
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    for nested in ("repulsion", "measurement"):
        if nested in overrides:
            overrides[nested] = dict(overrides[nested])
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        problems = [
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
            for e in exc.errors(include_url=False, include_input=False)
        ]
        raise StartError(f"invalid settings: {'; '.join(problems)}") from None


def check_models_dir(folder: Path | None) -> None:
    """Raise :class:`StartError` unless ``folder`` is None (the bundled models) or a folder with
    at least one ``NAME.json`` + ``NAME.safetensors`` checkpoint."""
    if folder is None:
        return
    fix = "pass --models DIR with NAME.json + NAME.safetensors checkpoints, or no --models for "
    fix += "the bundled models"
    if not folder.is_dir():
        raise StartError(f"models folder {folder} does not exist; {fix}")
    if not any(p.with_suffix(".safetensors").is_file() for p in folder.glob("*.json")):
        raise StartError(f"models folder {folder} holds no checkpoint; {fix}")


def check_exposure(settings: Settings) -> None:
    """Raise :class:`StartError` when the service would be reachable beyond loopback without a
    token and without ``--insecure`` (:func:`sqpd.service.exposure.refusal`)."""
    from sqpd.service.exposure import refusal

    reason = refusal(settings)
    if reason is not None:
        raise StartError(reason)


def bind_http(host: str, port: int) -> socket.socket:
    """The HTTP socket, bound and listening, so that a taken port fails before anything starts.

    Raises:
        StartError: the host does not resolve, or the address cannot be bound.
    """
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise StartError(
            f"HTTP host {host!r} does not resolve ({exc}); pass --host ADDRESS"
        ) from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        reason = {
            errno.EADDRINUSE: "address in use",
            errno.EADDRNOTAVAIL: "not an address of this machine",
            errno.EACCES: "permission denied",
        }.get(exc.errno or 0, exc.strerror or str(exc))
        raise StartError(
            f"HTTP cannot listen on {host}:{port} ({reason}); pass --port PORT or --host ADDRESS"
        ) from None
    return sock


def open_zenoh(settings: Settings) -> Any:
    """The service's Zenoh session (None with Zenoh off); :class:`StartError` when it cannot
    open."""
    if not settings.zenoh_enabled:
        return None
    from sqpd.service.zenoh_server import ZenohStartError, open_session

    try:
        return open_session(settings)
    except ZenohStartError as exc:
        raise StartError(str(exc)) from None


# -------------------------------------------------------------------------- serve: run


def _run_serve(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, args.log_format)
    settings = serve_settings(args)
    check_exposure(settings)
    check_models_dir(settings.models_dir)
    sock = bind_http(settings.host, settings.port)
    session = None
    try:
        session = open_zenoh(settings)
        import uvicorn

        from sqpd.service.app import create_app

        app = create_app(settings, zenoh_session=session)
        config = uvicorn.Config(app, log_config=None, log_level=args.log_level, access_log=False)
        host, port = sock.getsockname()[:2]
        log.info("HTTP on http://%s:%d (API docs at /docs)", host, port)
        uvicorn.Server(config).run(sockets=[sock])
    finally:  # the lifespan's shutdown closed both already, unless uvicorn failed to start
        sock.close()
        if session is not None:
            session.close()
    return 0


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), value.strip()


def _setting(
    group: argparse._ArgumentGroup, flag: str, field: str, text: str, default: str, **kw: Any
) -> None:
    """A flag for the setting ``field``: None unless given (then the environment variable or the
    setting's default applies); its help names both."""
    env = f"SQPD_{field.upper()}" + ("__KEY" if kw.get("type") is _key_value else "")
    kw.setdefault("default", None)
    kw.setdefault("metavar", "N" if kw.get("type") is int else None)
    group.add_argument(flag, dest=field, help=f"{text} (default: {default}; {env})", **kw)


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = sub.add_parser(
        "serve",
        help="serve predict/repulse/recognize/rollout over HTTP and Zenoh (settings: SQPD_*)",
        description="Serve the models over HTTP (FastAPI; API docs at /docs and /redoc) and "
        "Zenoh (queryables and a stream under the key prefix). Each setting is a flag or an "
        "SQPD_* environment variable; a flag wins. The settings, the models folder, the HTTP "
        "port and the Zenoh session are checked before the models load: a problem stops the "
        "command with one line on stderr and exit status 2.",
    )
    key_value = {"type": _key_value, "action": "append", "metavar": "KEY=VALUE"}
    endpoint = {"action": "append", "metavar": "ENDPOINT"}
    http = serve.add_argument_group("HTTP")
    _setting(http, "--host", "host", "HTTP bind address", "127.0.0.1", metavar="ADDRESS")
    _setting(http, "--port", "port", "HTTP port; 0: any free one", "8000", type=int)
    _setting(
        http, "--token", "auth_token", "bearer token required on /v1/* and as every Zenoh "
        "query's attachment (prefer the variable: a flag shows in the process list)",
        "none, no authentication", metavar="TOKEN",
    )  # fmt: skip
    _setting(http, "--insecure", "insecure", "serve beyond loopback without a token "
             "(refused otherwise)", "off", action="store_const", const=True)  # fmt: skip
    _setting(http, "--max-body-bytes", "max_body_bytes", "request body cap, bytes; beyond: 413",
             "16777216", type=int)  # fmt: skip
    models = serve.add_argument_group("models")
    _setting(
        models, "--models", "models_dir", "folder of NAME.json + NAME.safetensors checkpoints",
        "the bundled models", type=Path, metavar="DIR",
    )  # fmt: skip
    _setting(models, "--torch-threads", "torch_threads", "torch intra-op threads", "1", type=int)
    _setting(
        models, "--segmenter", "segmenter", "R-path segmenter of requests that name none",
        "contact", choices=SEGMENTERS,
    )  # fmt: skip
    _setting(
        models, "--table-z", "table_z", "table-top height of requests that omit it, m",
        "none: inferred per request, with a warning",
        type=float, metavar="Z",
    )  # fmt: skip
    _setting(
        models, "--repulsion", "repulsion", "a repulsion setting, e.g. max_iterations=100; "
        "repeatable", "RepulsionConfig's, beta from the models folder", **key_value,
    )  # fmt: skip
    _setting(
        models, "--measurement", "measurement", "how reported penetration is measured, e.g. "
        "voxel_size=0.002; repeatable", "voxel_size=0.005, distance=normalized", **key_value,
    )  # fmt: skip
    limits = serve.add_argument_group("batching and limits")
    _setting(limits, "--max-batch-size", "max_batch_size", "requests per model call", "32",
             type=int)  # fmt: skip
    _setting(limits, "--max-delay-ms", "max_delay_ms", "how long a batch waits for more "
             "requests, ms", "0.0", type=float, metavar="MS")  # fmt: skip
    _setting(limits, "--queue-size", "queue_size", "queued requests; beyond: 503", "256",
             type=int)  # fmt: skip
    _setting(limits, "--request-timeout-s", "request_timeout_s", "request deadline from "
             "arrival, s; past it: 504", "30.0", type=float, metavar="S")  # fmt: skip
    _setting(limits, "--watchdog-grace-s", "watchdog_grace_s", "/readyz is 503 while one model "
             "call runs this long past its deadline, s", "2.0", type=float,
             metavar="S")  # fmt: skip
    _setting(limits, "--max-points", "max_points", "points per cloud", "200000", type=int)
    _setting(limits, "--max-objects", "max_objects", "objects per scene", "16", type=int)
    _setting(limits, "--max-pushes", "max_pushes", "pushes per rollout", "32", type=int)
    _setting(limits, "--max-work", "max_work", "work budget of one request, voxel pairs; "
             "beyond: 422", "400000000.0", type=float, metavar="W")  # fmt: skip
    _setting(limits, "--max-plan-candidates", "max_plan_candidates", "candidate sequences of "
             "one plan, candidates x (1 + cem_iterations); beyond: 422", "3000",
             type=int)  # fmt: skip
    _setting(limits, "--max-plan-horizon", "max_plan_horizon", "pushes per plan candidate; "
             "beyond: 422", "5", type=int)  # fmt: skip
    zenoh = serve.add_argument_group("Zenoh")
    _setting(zenoh, "--no-zenoh", "zenoh_enabled", "HTTP only: no Zenoh session", "Zenoh on",
             action="store_const", const=False)  # fmt: skip
    _setting(zenoh, "--zenoh-mode", "zenoh_mode", "session mode", "peer",
             choices=("peer", "client"))  # fmt: skip
    _setting(zenoh, "--zenoh-listen", "zenoh_listen", "listen endpoint (peer mode); "
             "repeatable", "tcp/127.0.0.1:7447", **endpoint)  # fmt: skip
    _setting(zenoh, "--zenoh-connect", "zenoh_connect", "connect endpoint (the router in "
             "client mode); repeatable", "none", **endpoint)  # fmt: skip
    _setting(zenoh, "--zenoh-prefix", "zenoh_prefix", "key-expression prefix", "sqpd/v1",
             metavar="PREFIX")  # fmt: skip
    _setting(zenoh, "--zenoh-multicast-scouting", "zenoh_multicast_scouting", "find peers "
             "and routers by multicast", "off", action="store_const", const=True)  # fmt: skip
    _setting(zenoh, "--zenoh-config", "zenoh_config_file", "Zenoh JSON5 configuration (TLS, "
             "access control), applied first", "none", type=Path, metavar="FILE")  # fmt: skip
    _setting(zenoh, "--replica-id", "replica_id", "serve as replica ID of several behind "
             "Zenoh routers (complete queryables, a liveliness token, a 2 s link lease)",
             "none, a lone service", metavar="ID")  # fmt: skip
    _setting(zenoh, "--zenoh-link-lease-ms", "zenoh_link_lease_ms", "Zenoh link lease, ms",
             "Zenoh's 10000, 2000 for a replica", type=int, metavar="MS")  # fmt: skip
    _setting(zenoh, "--zenoh-workers", "zenoh_workers", "threads decoding and answering "
             "queries", "4", type=int)  # fmt: skip
    _setting(zenoh, "--zenoh-queue-size", "zenoh_queue_size", "Zenoh requests in flight; "
             "beyond: 'overloaded'", "64", type=int)  # fmt: skip
    _setting(zenoh, "--zenoh-queue-bytes", "zenoh_queue_bytes", "payload bytes of the Zenoh "
             "requests in flight; beyond: 'overloaded'", "67108864", type=int)  # fmt: skip
    logs = serve.add_argument_group("logging")
    logs.add_argument(
        "--log-level", default="info", choices=LOG_LEVELS,
        help="lowest level logged, by sqpd and uvicorn",
    )  # fmt: skip
    logs.add_argument(
        "--log-format", default="plain", choices=LOG_FORMATS,
        help="plain lines, or JSON lines with time, level, logger, message",
    )  # fmt: skip
    serve.set_defaults(handler=_run_serve)


# -------------------------------------------------------------------------------- router


def _run_router(args: argparse.Namespace) -> int:
    configure_logging(args.log_level, args.log_format)
    from sqpd.service.router import router_config, run_router

    if args.print_config:
        print(json.dumps(router_config(args.listen, args.connect or [], args.lease_ms), indent=2))
        return 0
    try:
        run_router(args.listen, args.connect or [], args.lease_ms)
    except Exception as exc:  # Zenoh's own error types: listen endpoint in use, bad endpoint
        text = " ".join(str(exc).split())
        raise StartError(f"the Zenoh router cannot start on {', '.join(args.listen)}: {text}; "
                         "pass --listen ENDPOINT") from None  # fmt: skip
    return 0


def _add_router(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from sqpd.service.router import ROUTER_LEASE_MS

    router = sub.add_parser(
        "router",
        help="run a Zenoh router for replicas and clients (where zenohd is not installed)",
        description="A Zenoh router as a Python session in router mode. Routers given each "
        "other's endpoints (--connect) form a mesh; replicas (sqpd serve --replica-id ID "
        "--zenoh-mode client) and clients connect to any of them. Scouting is off.",
    )
    router.add_argument(
        "--listen",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeatable",
    )
    router.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="another router of the mesh; repeatable (default: none)")  # fmt: skip
    router.add_argument("--lease-ms", type=int, default=ROUTER_LEASE_MS, metavar="MS",
                        help="link lease: a silent peer is dropped after it, ms")  # fmt: skip
    router.add_argument(
        "--print-config",
        action="store_true",
        help="print the configuration as JSON (for zenohd --config) and exit",
    )
    router.add_argument(
        "--log-level", default="info", choices=LOG_LEVELS, help="lowest level logged"
    )
    router.add_argument("--log-format", default="plain", choices=LOG_FORMATS,
                        help="plain or JSON lines")  # fmt: skip
    router.set_defaults(handler=_run_router)


# --------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqpd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"sqpd {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=CommandParser)
    sub = cast("argparse._SubParsersAction[argparse.ArgumentParser]", commands)
    add_demo_commands(sub)
    add_data_commands(sub)
    add_models_commands(sub)
    _add_serve(sub)
    _add_router(sub)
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
    except (ValueError, FileNotFoundError, PermissionError, StartError) as exc:
        print(f"sqpd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
