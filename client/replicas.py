"""Several replicas of the service behind Zenoh routers: their keys, which are alive, which one
gets the next request, and what each request came to. No torch; Zenoh only in
:class:`ReplicaWatch`, which keeps a :class:`ReplicaSet` up to date from the replicas' liveliness
tokens for :class:`~sqpd.client.zenoh_client.ZenohClient`.

A replica (``sqpd serve --replica-id ID``) declares a liveliness token :func:`token_key` and
answers the operations on ``<prefix>/<op>`` and on its own :func:`operation_key`. A client that
sees tokens sends each request to the live replica with the fewest requests outstanding (ties
go round the replicas in turn) on that replica's key; a replica that let a query go unanswered
(no reply, timeout) is passed over for :attr:`ReplicaSet.quarantine_s` while others are live.
Every operation is a pure function of its request (:data:`IDEMPOTENT_OPERATIONS`), so a request
that got no reply may be sent again, once, to another replica.
"""

from __future__ import annotations

import itertools
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from sqpd.client.registry import OPERATIONS

#: The key chunk under the prefix that holds the replicas' own keys and tokens.
REPLICA_CHUNK = "replica"
#: Operations that may be sent twice: each answer depends on its request only (``models``
#: reads the service's model list).
IDEMPOTENT_OPERATIONS: frozenset[str] = frozenset((*OPERATIONS, "models"))


def token_key(prefix: str, replica_id: str) -> str:
    """The liveliness token of replica ``replica_id``: ``<prefix>/replica/<id>``."""
    return f"{prefix}/{REPLICA_CHUNK}/{replica_id}"


def tokens_key(prefix: str) -> str:
    """The key expression matching every replica's token."""
    return f"{prefix}/{REPLICA_CHUNK}/*"


def operation_key(prefix: str, replica_id: str, operation: str) -> str:
    """Replica ``replica_id``'s own queryable of ``operation``: ``<prefix>/replica/<id>/<op>``."""
    return f"{token_key(prefix, replica_id)}/{operation}"


def replica_of(key: str, prefix: str) -> str | None:
    """The replica id of a token key (:func:`token_key`), or None for another key."""
    head = f"{prefix}/{REPLICA_CHUNK}/"
    if not key.startswith(head):
        return None
    rest = key[len(head) :]
    return rest if rest and "/" not in rest else None


@dataclass(frozen=True)
class Delivery:
    """How one request was delivered.

    Attributes:
        replica: the replica that answered (None: the request went to the shared key
            ``<prefix>/<op>``, no replica tokens were seen).
        key: the key expression of the query that was answered.
        attempts: queries sent for the request (failovers and retries included).
        failed_over: replicas tried before, that gave no reply or timed out, in order.
    """

    replica: str | None
    key: str
    attempts: int
    failed_over: tuple[str, ...] = ()

    @property
    def retried(self) -> bool:
        """Whether the request was sent again to another replica."""
        return bool(self.failed_over)


_DELIVERIES: dict[int, Delivery] = {}
_DELIVERIES_LOCK = threading.Lock()


def record_delivery(answer: object, delivery: Delivery) -> None:
    """Remember how ``answer`` was delivered (:func:`delivery_of`) while ``answer`` lives."""
    ident = id(answer)
    with _DELIVERIES_LOCK:
        _DELIVERIES[ident] = delivery
    weakref.finalize(answer, _forget, ident)


def _forget(ident: int) -> None:
    with _DELIVERIES_LOCK:
        _DELIVERIES.pop(ident, None)


def delivery_of(answer: object) -> Delivery | None:
    """How an answer of :class:`~sqpd.client.zenoh_client.ZenohClient` was delivered (the
    replica that answered, the failover), or None for an answer it did not return."""
    with _DELIVERIES_LOCK:
        return _DELIVERIES.get(id(answer))


@dataclass
class ReplicaStats:
    """Counts of one replica, as this client saw them.

    Attributes:
        sent: queries sent to it.
        answered: queries it answered (a reply or an error reply).
        unanswered: queries that got no reply from it or timed out.
        outstanding: queries sent and not yet settled.
        alive: whether its liveliness token is declared now.
    """

    sent: int = 0
    answered: int = 0
    unanswered: int = 0
    outstanding: int = 0
    alive: bool = True


@dataclass(frozen=True)
class ClientMetrics:
    """A snapshot of a client's counts.

    Attributes:
        replicas: id → :class:`ReplicaStats` of every replica seen.
        shared: requests answered on the shared key ``<prefix>/<op>`` (no live replica known).
        failovers: requests sent again to another replica after no reply or a timeout.
        failed: requests that ended in an error raised to the caller.
    """

    replicas: dict[str, ReplicaStats]
    shared: int
    failovers: int
    failed: int


@dataclass
class ReplicaSet:
    """The live replicas, their outstanding queries, and the client's counts (thread-safe).

    Attributes:
        quarantine_s: seconds a replica that left a query unanswered is passed over while
            another replica is live.
        clock: monotonic seconds (inject for tests).
    """

    quarantine_s: float = 3.0
    clock: Callable[[], float] = time.monotonic
    _stats: dict[str, ReplicaStats] = field(default_factory=dict)
    _suspect_until: dict[str, float] = field(default_factory=dict)
    _turn: itertools.count[int] = field(default_factory=itertools.count)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    shared: int = 0
    failovers: int = 0
    failed: int = 0

    def alive(self, replica: str) -> None:
        """A replica's token appeared."""
        with self._lock:
            self._stats.setdefault(replica, ReplicaStats()).alive = True

    def gone(self, replica: str) -> None:
        """A replica's token went away (the replica ended, or its link lease expired)."""
        with self._lock:
            if replica in self._stats:
                self._stats[replica].alive = False

    def live(self) -> list[str]:
        """The replicas whose tokens are declared, sorted."""
        with self._lock:
            return sorted(r for r, s in self._stats.items() if s.alive)

    def pick(self, exclude: frozenset[str] = frozenset()) -> str | None:
        """The live replica not in ``exclude`` with the fewest outstanding queries, skipping
        quarantined ones while any other is left; None when no replica is live. Counts the
        query as sent and outstanding: settle it with :meth:`settle`."""
        with self._lock:
            now = self.clock()
            live = [r for r, s in self._stats.items() if s.alive and r not in exclude]
            healthy = [r for r in live if self._suspect_until.get(r, 0.0) <= now]
            candidates = sorted(healthy or live)
            if not candidates:
                return None
            least = min(self._stats[r].outstanding for r in candidates)
            tied = [r for r in candidates if self._stats[r].outstanding == least]
            chosen = tied[next(self._turn) % len(tied)]
            stats = self._stats[chosen]
            stats.sent += 1
            stats.outstanding += 1
            return chosen

    def settle(self, replica: str, answered: bool) -> None:
        """A query sent to ``replica`` ended: with an answer, or unanswered (no reply, timeout:
        the replica is quarantined)."""
        with self._lock:
            stats = self._stats.setdefault(replica, ReplicaStats(alive=False))
            stats.outstanding -= 1
            if answered:
                stats.answered += 1
                self._suspect_until.pop(replica, None)
            else:
                stats.unanswered += 1
                self._suspect_until[replica] = self.clock() + self.quarantine_s

    def count(self, *, shared: int = 0, failovers: int = 0, failed: int = 0) -> None:
        with self._lock:
            self.shared += shared
            self.failovers += failovers
            self.failed += failed

    def metrics(self) -> ClientMetrics:
        with self._lock:
            copies = {r: ReplicaStats(**vars(s)) for r, s in self._stats.items()}
            return ClientMetrics(copies, self.shared, self.failovers, self.failed)


class ReplicaWatch:
    """Keeps ``replicas`` in step with the liveliness tokens under ``prefix`` on ``session``:
    a subscriber (with the tokens already declared as history) and, at start, a liveliness
    ``get`` so that the replicas are known when the constructor returns. The subscriber's
    callback runs on a Zenoh thread and only updates the set. ``close()`` it."""

    def __init__(self, session: Any, prefix: str, replicas: ReplicaSet, timeout: float = 2.0):
        import zenoh

        self._delete = zenoh.SampleKind.DELETE
        self._prefix = prefix
        self._replicas = replicas
        key = tokens_key(prefix)
        liveliness = session.liveliness()
        self._subscriber = liveliness.declare_subscriber(key, self._on_sample, history=True)
        for reply in liveliness.get(key, timeout=timeout):
            if reply.ok is not None:
                self._on_sample(reply.ok)

    def _on_sample(self, sample: Any) -> None:
        replica = replica_of(str(sample.key_expr), self._prefix)
        if replica is None:
            return
        if sample.kind == self._delete:
            self._replicas.gone(replica)
        else:
            self._replicas.alive(replica)

    def close(self) -> None:
        self._subscriber.undeclare()


__all__ = [
    "IDEMPOTENT_OPERATIONS",
    "REPLICA_CHUNK",
    "ClientMetrics",
    "Delivery",
    "ReplicaSet",
    "ReplicaStats",
    "ReplicaWatch",
    "delivery_of",
    "operation_key",
    "record_delivery",
    "replica_of",
    "token_key",
    "tokens_key",
]
