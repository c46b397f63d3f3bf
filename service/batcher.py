"""One micro-batcher in front of the model core, shared by HTTP and Zenoh.

Requests are queued (bounded: :class:`QueueFull` when full; HTTP answers 503, Zenoh an error
reply) and a single worker thread takes them in batches: a batch starts with the oldest queued
request and closes when it holds ``max_batch_size`` requests or when ``max_delay`` has passed
since that first request was queued (0: take only what is already waiting, never wait). Each
batch is split by operation and every group is one call of the handler, so the model runs once
for many requests. The worker thread is the only thread that runs model code.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol


class QueueFull(RuntimeError):  # noqa: N818 - the name the API documents
    """The batcher's queue is full: the service is overloaded (HTTP 503)."""


class BatcherClosed(RuntimeError):  # noqa: N818 - the name the API documents
    """The batcher has been stopped."""


@dataclass(frozen=True)
class Completed:
    """A request's result and where its time went.

    Attributes:
        value: what the handler returned for the request.
        queue_s: seconds between submission and the start of its batch's model call.
        compute_s: seconds of the model call of its operation group.
        batch_size: requests in that model call.
    """

    value: Any
    queue_s: float
    compute_s: float
    batch_size: int


class BatchObserver(Protocol):
    """Receives the batcher's metrics (the service's Prometheus metrics implement it)."""

    def batch(self, operation: str, size: int, compute_s: float) -> None: ...

    def queued(self, operation: str, queue_s: float) -> None: ...

    def depth(self, depth: int) -> None: ...


#: handler(operation, payloads) → one result per payload; a result may be an exception, which
#: is raised to that request's caller. Raising fails the whole group.
Handler = Callable[[str, Sequence[Any]], Sequence[Any]]


@dataclass
class _Job:
    operation: str
    payload: Any
    enqueued: float
    future: Future[Completed] = field(default_factory=Future)


_STOP = object()


class MicroBatcher:
    """Bounded queue + one worker thread calling ``handler`` on batches.

    Args:
        handler: see :data:`Handler`.
        max_batch_size: requests per batch (all operations together).
        max_delay_s: longest wait for more requests, counted from the first queued one.
        queue_size: queued requests beyond which :meth:`submit` raises :class:`QueueFull`.
        observer: metrics sink, or None.
        on_start: called once in the worker thread before the first batch (e.g. to set the
            torch thread count for that thread).
    """

    def __init__(
        self,
        handler: Handler,
        *,
        max_batch_size: int = 32,
        max_delay_s: float = 0.0,
        queue_size: int = 256,
        observer: BatchObserver | None = None,
        on_start: Callable[[], None] | None = None,
    ) -> None:
        if max_batch_size < 1 or queue_size < 1 or max_delay_s < 0:
            raise ValueError("need max_batch_size >= 1, queue_size >= 1, max_delay_s >= 0")
        self._handler = handler
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._observer = observer
        self._on_start = on_start
        self._thread: threading.Thread | None = None
        self._closed = False
        self.batches = 0
        self.largest_batch = 0

    @property
    def depth(self) -> int:
        """Requests waiting now."""
        return self._queue.qsize()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="sqpd-batcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop taking requests, finish the queued ones, join the worker."""
        self._closed = True
        if self._thread is None:
            return
        while True:
            try:
                self._queue.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                if not self._thread.is_alive():
                    break
        self._thread.join(timeout)
        self._thread = None

    def submit(self, operation: str, payload: Any) -> Future[Completed]:
        """Queue one request; the future resolves to a :class:`Completed` or raises.

        Raises:
            QueueFull: the queue holds ``queue_size`` requests.
            BatcherClosed: after :meth:`stop`.
        """
        if self._closed:
            raise BatcherClosed("the service is shutting down")
        job = _Job(operation, payload, time.perf_counter())
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            raise QueueFull(
                f"the request queue is full ({self._queue.maxsize} requests waiting)"
            ) from None
        if self._observer is not None:
            self._observer.depth(self._queue.qsize())
        return job.future

    # ----------------------------------------------------------------------------- worker

    def _collect(self, first: _Job) -> tuple[list[_Job], bool]:
        batch = [first]
        deadline = first.enqueued + self.max_delay_s
        stop = False
        while len(batch) < self.max_batch_size:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    item = self._queue.get(timeout=remaining)
                except queue.Empty:
                    break
            if item is _STOP:
                stop = True
                break
            batch.append(item)
        return batch, stop

    def _run(self) -> None:
        if self._on_start is not None:
            self._on_start()
        stop = False
        while not stop:
            first = self._queue.get()
            if first is _STOP:
                break
            batch, stop = self._collect(first)
            if self._observer is not None:
                self._observer.depth(self._queue.qsize())
            self._execute(batch)
        # Answer whatever is still queued after the stop marker with an error.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _Job) and item.future.set_running_or_notify_cancel():
                item.future.set_exception(BatcherClosed("the service is shutting down"))

    def _alone(self, operation: str, job: _Job) -> Any:
        """The result of one request run by itself (an exception is returned, not raised)."""
        try:
            results = self._handler(operation, [job.payload])
            return results[0] if len(results) == 1 else RuntimeError("handler result count")
        except Exception as exc:
            return exc

    def _execute(self, batch: list[_Job]) -> None:
        live = [job for job in batch if job.future.set_running_or_notify_cancel()]
        groups: dict[str, list[_Job]] = {}
        for job in live:
            groups.setdefault(job.operation, []).append(job)
        for operation, jobs in groups.items():
            start = time.perf_counter()
            try:
                results: Sequence[Any] = self._handler(operation, [j.payload for j in jobs])
                if len(results) != len(jobs):
                    raise RuntimeError(
                        f"handler returned {len(results)} results for {len(jobs)} requests"
                    )
            except Exception as exc:
                # One bad request must not fail its batch-mates: retry each alone.
                results = [exc] if len(jobs) == 1 else [self._alone(operation, j) for j in jobs]
            compute = time.perf_counter() - start
            self.batches += 1
            self.largest_batch = max(self.largest_batch, len(jobs))
            if self._observer is not None:
                self._observer.batch(operation, len(jobs), compute)
            for job, result in zip(jobs, results, strict=True):
                queued = start - job.enqueued
                if self._observer is not None:
                    self._observer.queued(operation, queued)
                if isinstance(result, BaseException):
                    job.future.set_exception(result)
                else:
                    job.future.set_result(Completed(result, queued, compute, len(jobs)))
