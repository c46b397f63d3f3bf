"""``sqpd router``: a Zenoh router for replicas and clients, as a Python session in router mode
(for where ``zenohd`` is not installed; :func:`router_config` prints the same configuration as
JSON5 for ``zenohd --config``).

Routers given each other's endpoints (``--connect``) form a mesh: replicas and clients in client
mode connect to any of them (give them every router's endpoint; a session moves to the next
when its router goes). Scouting is off: the mesh is what the endpoints say. The link lease is
short (:data:`ROUTER_LEASE_MS`), so that a router that hangs is left within about that time.

The router checks no token: it carries queries and answers, the replicas check the token and
sign their answers, as without a router.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Sequence
from typing import Any

log = logging.getLogger(__name__)

#: The router's ``transport/link/tx/lease``, ms (Zenoh's default: 10 000).
ROUTER_LEASE_MS = 2000


def router_config(
    listen: Sequence[str], connect: Sequence[str] = (), lease_ms: int = ROUTER_LEASE_MS
) -> dict[str, Any]:
    """The router's Zenoh configuration (mode, endpoints, scouting off, link lease)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}}},
    }


def open_router(listen: Sequence[str], connect: Sequence[str] = (),
                lease_ms: int = ROUTER_LEASE_MS) -> Any:  # fmt: skip
    """An open Zenoh session routing for others on ``listen``, meshed with ``connect``."""
    import zenoh

    return zenoh.open(zenoh.Config.from_json5(json.dumps(router_config(listen, connect, lease_ms))))


def run_router(listen: Sequence[str], connect: Sequence[str] = (),
               lease_ms: int = ROUTER_LEASE_MS) -> None:  # fmt: skip
    """Route until SIGTERM or SIGINT."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(listen, connect, lease_ms)
    log.info("zenoh router listening on %s%s", ", ".join(listen),
             f", meshed with {', '.join(connect)}" if connect else "")  # fmt: skip
    try:
        stop.wait()
    finally:
        session.close()


__all__ = ["ROUTER_LEASE_MS", "open_router", "router_config", "run_router"]
