"""One micro-batcher in front of the model core, shared by HTTP and Zenoh.

Requests are queued (bounded: :class:`QueueFull` when full; HTTP answers 503, Zenoh an error
reply) and a single worker thread takes them in batches: a batch starts with the oldest queued
request and closes when it holds ``max_batch_size`` requests or when ``max_delay`` has passed
since that first request was queued (0: take only what is already waiting, never wait). Each
batch is split by operation and every group is one call of the handler, so the model runs once
for many requests. The worker thread is the only thread that runs model code.

A request may carry a deadline: if it has passed when its group is about to run, the request is
answered with :class:`DeadlineExceeded` and never reaches the handler (its client has given up).
The handler gets the deadlines of the requests it runs, to stop their work between steps once
they have passed. :class:`DeadlineTimer` is the one thread that fails the futures of requests
still queued or running at their deadline (the engine uses it; a heap, not a thread per
request). :attr:`MicroBatcher.running` says which group the worker runs since when, for a
watchdog (:meth:`MicroBatcher.overdue`: the worker stuck past its group's deadline).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Protocol

log = logging.getLogger(__name__)


class QueueFull(RuntimeError):  # noqa: N818 - the name the API documents
    """The batcher's queue is full: the service is overloaded (HTTP 503)."""


class BatcherClosed(RuntimeError):  # noqa: N818 - the name the API documents
    """The batcher has been stopped."""


class DeadlineExceeded(TimeoutError):  # noqa: N818 - the name the API documents
    """A request's deadline passed before it was answered (HTTP 504 ``timeout``).

    Attributes:
        waited_s: seconds the request had waited when it was given up.
        timeout_s: the deadline in seconds from the request's arrival, when known.
    """

    def __init__(self, waited_s: float, timeout_s: float | None = None) -> None:
        self.waited_s = waited_s
        self.timeout_s = timeout_s
        limit = "its deadline" if timeout_s is None else f"the request deadline of {timeout_s:g} s"
        super().__init__(f"no answer within {limit} (waited {waited_s:.3f} s)")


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

    def expired(self, operation: str, queue_s: float) -> None:
        """A request dropped unrun: its deadline passed after ``queue_s`` in the queue."""

    def depth(self, depth: int) -> None: ...

    def isolated(self, operation: str, size: int) -> None:
        """A group of ``size`` requests failed as a whole and was rerun one by one (the
        handler answers wrong input per request, so only an internal error gets here)."""


#: handler(operation, payloads, deadlines) → one result per payload; ``deadlines`` holds each
#: payload's :func:`time.perf_counter` deadline (None: none), past which its work may stop. A
#: result may be an exception, which is raised to that request's caller. Raising fails the whole
#: group: its requests still within their deadlines are then rerun one by one (so that one
#: request's internal error cannot fail the others), which is why a handler should return a
#: request's refusal in its place rather than raise it.
Handler = Callable[[str, Sequence[Any], Sequence[float | None]], Sequence[Any]]


@dataclass(frozen=True)
class RunningGroup:
    """The group the worker runs now.

    Attributes:
        operation: its operation. size: its requests.
        started: the :func:`time.perf_counter` instant its model call began.
        deadline: the last of its requests' deadlines, None when one has none.
    """

    operation: str
    size: int
    started: float
    deadline: float | None


@dataclass
class _Job:
    operation: str
    payload: Any
    enqueued: float
    deadline: float | None = None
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
        #: The group in the handler now (set and cleared by the worker thread), or None.
        self.running: RunningGroup | None = None

    @property
    def depth(self) -> int:
        """Requests waiting now."""
        return self._queue.qsize()

    def overdue(self, grace_s: float = 0.0) -> RunningGroup | None:
        """The running group when it is still in the handler more than ``grace_s`` seconds
        after its deadline (the worker is stuck), else None."""
        group = self.running
        if group is None or group.deadline is None:
            return None
        return group if time.perf_counter() > group.deadline + grace_s else None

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

    def submit(
        self, operation: str, payload: Any, deadline: float | None = None
    ) -> Future[Completed]:
        """Queue one request; the future resolves to a :class:`Completed` or raises.

        Args:
            operation: the handler's operation name (requests are grouped by it).
            payload: what the handler gets for this request.
            deadline: a :func:`time.perf_counter` instant; if it has passed when the request's
                group is about to run, the future raises :class:`DeadlineExceeded` and the
                handler never sees the payload. None: no deadline.

        Raises:
            QueueFull: the queue holds ``queue_size`` requests.
            BatcherClosed: after :meth:`stop`.
        """
        if self._closed:
            raise BatcherClosed("the service is shutting down")
        job = _Job(operation, payload, time.perf_counter(), deadline)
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
        """The result of one request run by itself (an exception is returned, not raised);
        :class:`DeadlineExceeded` without running it once its deadline has passed."""
        now = time.perf_counter()
        if job.deadline is not None and job.deadline <= now:
            return DeadlineExceeded(now - job.enqueued)
        try:
            results = self._handler(operation, [job.payload], [job.deadline])
            return results[0] if len(results) == 1 else RuntimeError("handler result count")
        except Exception as exc:
            return exc

    def _unexpired(self, operation: str, jobs: list[_Job]) -> list[_Job]:
        """``jobs`` less those past their deadline, which are answered DeadlineExceeded."""
        now = time.perf_counter()
        kept = []
        for job in jobs:
            if job.deadline is None or job.deadline > now:
                kept.append(job)
                continue
            waited = now - job.enqueued
            if self._observer is not None:
                self._observer.expired(operation, waited)
            job.future.set_exception(DeadlineExceeded(waited))
        return kept

    def _execute(self, batch: list[_Job]) -> None:
        live = [job for job in batch if job.future.set_running_or_notify_cancel()]
        groups: dict[str, list[_Job]] = {}
        for job in live:
            groups.setdefault(job.operation, []).append(job)
        for operation, group in groups.items():
            # Checked per group: an earlier group's model call may outlast a deadline.
            jobs = self._unexpired(operation, group)
            if not jobs:
                continue
            start = time.perf_counter()
            deadlines = [j.deadline for j in jobs]
            latest = None if None in deadlines else max(d for d in deadlines if d is not None)
            self.running = RunningGroup(operation, len(jobs), start, latest)
            try:
                results: Sequence[Any] = self._handler(
                    operation, [j.payload for j in jobs], deadlines
                )
                if len(results) != len(jobs):
                    raise RuntimeError(
                        f"handler returned {len(results)} results for {len(jobs)} requests"
                    )
            except Exception as exc:
                # One bad request must not fail its batch-mates: retry each alone.
                if len(jobs) > 1 and self._observer is not None:
                    self._observer.isolated(operation, len(jobs))
                results = [exc] if len(jobs) == 1 else [self._alone(operation, j) for j in jobs]
            finally:
                self.running = None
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


class TimerHandle:
    """One callback scheduled on a :class:`DeadlineTimer`; :meth:`cancel` it once moot."""

    __slots__ = ("_callback", "_timer")

    def __init__(self, timer: DeadlineTimer, callback: Callable[[], None]) -> None:
        self._timer = timer
        self._callback: Callable[[], None] | None = callback

    def cancel(self) -> None:
        """Drop the callback (and what it references) unless it has run; idempotent."""
        self._timer._cancel(self)


class DeadlineTimer:
    """One daemon thread that calls callbacks at :func:`time.perf_counter` instants.

    Built for one entry per request at hundreds of requests per second: scheduling is a heap
    push, cancelling drops the callback at once and leaves a tombstone that is popped at its
    instant or swept when tombstones are most of the heap. Callbacks run in the timer thread
    and must be quick (failing a future is). The thread starts with the first entry.
    """

    def __init__(self, name: str = "sqpd-deadlines") -> None:
        self._name = name
        self._heap: list[tuple[float, int, TimerHandle]] = []
        self._order = itertools.count()
        self._tombstones = 0
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False

    def __len__(self) -> int:
        """Entries not yet run nor cancelled."""
        with self._cond:
            return len(self._heap) - self._tombstones

    def schedule(self, when: float, callback: Callable[[], None]) -> TimerHandle:
        """Call ``callback()`` in the timer thread at ``when`` (at once if it has passed).

        Raises:
            BatcherClosed: after :meth:`close`.
        """
        handle = TimerHandle(self, callback)
        with self._cond:
            if self._closed:
                raise BatcherClosed("the service is shutting down")
            heapq.heappush(self._heap, (when, next(self._order), handle))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
                self._thread.start()
            elif self._heap[0][2] is handle:
                self._cond.notify()  # a new earliest entry: wake the thread to wait less
        return handle

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread; entries not yet run are dropped."""
        with self._cond:
            self._closed = True
            for entry in self._heap:
                entry[2]._callback = None
            self._heap.clear()
            self._tombstones = 0
            self._cond.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    def _cancel(self, handle: TimerHandle) -> None:
        with self._cond:
            if handle._callback is None:
                return
            handle._callback = None
            self._tombstones += 1
            if self._tombstones > 64 and 2 * self._tombstones > len(self._heap):
                self._heap = [entry for entry in self._heap if entry[2]._callback is not None]
                heapq.heapify(self._heap)
                self._tombstones = 0

    def _next(self) -> Callable[[], None] | None:
        """Wait for the earliest due callback and take it; None once closed."""
        with self._cond:
            while not self._closed:
                if not self._heap:
                    self._cond.wait()
                    continue
                wait = self._heap[0][0] - time.perf_counter()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                handle = heapq.heappop(self._heap)[2]
                callback, handle._callback = handle._callback, None
                if callback is not None:
                    return callback
                self._tombstones -= 1
            return None

    def _run(self) -> None:
        while (callback := self._next()) is not None:
            try:
                callback()
            except Exception:
                log.exception("a deadline callback failed")
