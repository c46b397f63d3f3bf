"""Bounded intake between Zenoh's callbacks and the Zenoh server's worker threads.

A Zenoh callback may not block or call Zenoh, so it only *offers* work here. Admitted work
counts against a budget of items and payload bytes **in flight** (from the callback until the
answer is sent: the payload stays in memory that long) and runs on ``workers`` threads. Work
over the budget is not queued: its refusal (an ``overloaded`` error reply, or any other quick
answer) goes to one rejecting thread with a small bounded queue of its own; when even that is
full the query is dropped unanswered (its ``get`` ends with no reply). Memory held by waiting
Zenoh payloads is so bounded by ``max_bytes`` plus the rejecting queue's share.

Internal work (sending an answer once the model has run) is never refused: it is bounded by the
budget it was admitted under.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

Work = Callable[[], None]
_STOP: Any = object()


class Intake:
    """Worker threads fed by a budgeted queue, plus one rejecting thread.

    Args:
        workers: threads running admitted and internal work.
        max_items, max_bytes: the in-flight budget (items, payload bytes).
        reject_items, reject_bytes: what the rejecting queue may hold.
        name: thread-name prefix.
    """

    def __init__(
        self,
        workers: int,
        max_items: int,
        max_bytes: int,
        *,
        reject_items: int = 64,
        reject_bytes: int | None = None,
        name: str = "sqpd-zn",
    ) -> None:
        self.max_items, self.max_bytes = max_items, max_bytes
        self.reject_items = reject_items
        self.reject_bytes = max_bytes if reject_bytes is None else reject_bytes
        self._lock = threading.Lock()
        self.items = self.bytes = 0
        self._rejecting = [0, 0]  # items, bytes waiting in the rejecting queue
        self.refused = self.dropped = 0
        self._work: queue.Queue[Any] = queue.Queue()
        self._reject: queue.Queue[Any] = queue.Queue()
        self._threads = [
            threading.Thread(target=self._run, args=(self._work,), name=f"{name}-{i}", daemon=True)
            for i in range(workers)
        ]
        self._threads.append(
            threading.Thread(
                target=self._run, args=(self._reject,), name=f"{name}-reject", daemon=True
            )
        )
        self._closed = False
        for thread in self._threads:
            thread.start()

    # ------------------------------------------------------------------ from callbacks

    def admit(self, size: int) -> bool:
        """Take ``size`` payload bytes and one item of the in-flight budget, if they fit."""
        with self._lock:
            if self._closed or self.items >= self.max_items or self.bytes + size > self.max_bytes:
                return False
            self.items += 1
            self.bytes += size
            return True

    def release(self, size: int) -> None:
        """Give back what :meth:`admit` took (once the answer is sent)."""
        with self._lock:
            self.items -= 1
            self.bytes -= size

    def run(self, work: Work) -> None:
        """Run ``work`` on a worker (admitted or internal work; never refused)."""
        if not self._closed:
            self._work.put(work)

    def refuse(self, work: Work, size: int) -> bool:
        """Run the quick refusal ``work`` on the rejecting thread; False (dropped) when its
        queue is full."""
        with self._lock:
            items, held = self._rejecting
            if self._closed or items >= self.reject_items or held + size > self.reject_bytes:
                self.dropped += 1
                return False
            self._rejecting[0] += 1
            self._rejecting[1] += size
            self.refused += 1

        def refusal() -> None:
            try:
                work()
            finally:
                with self._lock:
                    self._rejecting[0] -= 1
                    self._rejecting[1] -= size

        self._reject.put(refusal)
        return True

    # ------------------------------------------------------------------------ threads

    def _run(self, source: queue.Queue[Any]) -> None:
        while (work := source.get()) is not _STOP:
            try:
                work()
            except Exception:
                log.exception("zenoh work failed")

    def close(self, timeout: float = 5.0) -> None:
        """Finish the queued work, then stop the threads."""
        with self._lock:
            self._closed = True
        for _ in self._threads[:-1]:
            self._work.put(_STOP)
        self._reject.put(_STOP)
        for thread in self._threads:
            thread.join(timeout)


__all__ = ["Intake"]
