"""One replica of several (``sqpd serve --replica-id ID``): what it declares on its Zenoh
session besides the plain service.

- Queryables declared ``complete`` on ``<prefix>/<op>`` (a client that knows nothing of
  replicas reaches the nearest one: Zenoh's default target sends a query to one complete
  queryable) and on the replica's own ``<prefix>/replica/<id>/<op>`` (where replica-aware
  clients send, :mod:`sqpd.client.replicas`).
- A liveliness token ``<prefix>/replica/<id>``: clients list and watch the live replicas by it.
- A short link lease (:data:`REPLICA_LEASE_MS`): a replica that hangs (stopped, swapping, cut
  off) is dropped by its router, and its token vanishes, within about that time instead of
  Zenoh's default 10 s.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from sqpd.client.replicas import operation_key, token_key
from sqpd.service.settings import Settings

log = logging.getLogger(__name__)

#: Link lease of a replica's session, ms, unless ``zenoh_link_lease_ms`` says otherwise.
REPLICA_LEASE_MS = 2000


def link_lease_ms(settings: Settings) -> int | None:
    """The session's ``transport/link/tx/lease``, ms; None: Zenoh's default."""
    if settings.zenoh_link_lease_ms is not None:
        return settings.zenoh_link_lease_ms
    return REPLICA_LEASE_MS if settings.replica_id is not None else None


def queryable_keys(settings: Settings, operation: str) -> list[str]:
    """The keys ``operation`` is served on: ``<prefix>/<op>``, and for a replica its own key."""
    prefix = settings.zenoh_prefix.rstrip("/")
    keys = [f"{prefix}/{operation}"]
    if settings.replica_id is not None:
        keys.append(operation_key(prefix, settings.replica_id, operation))
    return keys


class Announcement:
    """The replica's liveliness token ``<prefix>/replica/<id>`` on ``session``, declared once
    ``ready(timeout)`` says the models are loaded and warm (so that clients send nothing before),
    undeclared at :meth:`stop` (before the queryables go: clients move on first)."""

    def __init__(self, session: Any, settings: Settings, ready: Callable[[float], bool]) -> None:
        if settings.replica_id is None:
            raise ValueError("an announcement needs settings.replica_id")
        self.key = token_key(settings.zenoh_prefix.rstrip("/"), settings.replica_id)
        self._session = session
        self._ready = ready
        self._stopped = threading.Event()
        self._lock = threading.Lock()
        self._token: Any = None
        self._thread = threading.Thread(target=self._run, name="sqpd-replica-token", daemon=True)

    def start(self) -> Announcement:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stopped.is_set():
            if self._ready(0.2):
                with self._lock:
                    if not self._stopped.is_set():
                        self._token = self._session.liveliness().declare_token(self.key)
                        log.info("replica token %s declared", self.key)
                return

    @property
    def declared(self) -> bool:
        return self._token is not None

    def stop(self) -> None:
        with self._lock:
            self._stopped.set()
            token, self._token = self._token, None
        if token is not None:
            token.undeclare()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(5)


__all__ = ["REPLICA_LEASE_MS", "Announcement", "link_lease_ms", "queryable_keys"]
