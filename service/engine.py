"""The request path shared by HTTP and Zenoh: codec → schema → batcher → core → schema.

HTTP and Zenoh differ only in how bytes arrive and leave; both call :class:`Engine`:
:meth:`Engine.parse` (bytes → validated request, or :class:`RequestError`),
:meth:`Engine.submit` (→ a future of the response model, timing filled in), and
:func:`error_body` (any exception → HTTP status + :class:`ErrorBody`).

The engine is the one source of request deadlines (``request_timeout_s`` from a request's
arrival): the batcher drops a request whose deadline has passed before its model call, and the
future fails with :class:`~sqpd.service.batcher.DeadlineExceeded` (504 ``timeout``) at the
deadline even while the request is queued or running, so a stuck request is still answered.
Running work stops too: the core gets the group's :class:`~sqpd.models.deadline.Deadline`,
whose flag the deadline timer sets at the last of the group's deadlines, and the pipeline stops
between steps (pushes, repulsion iterations). :meth:`Engine.stuck` is the watchdog behind
``/readyz``: the worker still in one model call ``watchdog_grace_s`` after its deadline.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, InvalidStateError
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from pydantic import ValidationError

from sqpd.client import codec
from sqpd.client.registry import REQUEST_MODELS
from sqpd.client.schema import (
    ErrorBody,
    ErrorDetail,
    ModelsResponse,
    Timing,
    WireModel,
    error_details,
)
from sqpd.models.deadline import Cancelled, Deadline
from sqpd.models.threads import set_torch_threads
from sqpd.service import budget
from sqpd.service.batcher import (
    BatcherClosed,
    Completed,
    DeadlineExceeded,
    DeadlineTimer,
    MicroBatcher,
    QueueFull,
)
from sqpd.service.core import ModelCore, ModelNotLoaded
from sqpd.service.errors import RequestError as RequestError
from sqpd.service.planning import plan_requests
from sqpd.service.settings import Settings

log = logging.getLogger(__name__)

CoreFactory = Callable[[Settings], ModelCore]


class NotReady(RuntimeError):  # noqa: N818 - the name the API documents
    """The models are still loading or warming up."""


def error_body(exc: BaseException) -> tuple[int, ErrorBody]:
    """The HTTP status and error body for any exception of the request path."""
    if isinstance(exc, RequestError):
        return exc.status, exc.body()
    if isinstance(exc, ModelNotLoaded):
        err = RequestError(
            503,
            "model_not_loaded",
            str(exc),
            [ErrorDetail(field="model", rule="model_not_loaded", message=exc.reason)],
            model=exc.model,
        )
    elif isinstance(exc, QueueFull):
        err = RequestError(503, "queue_full", f"overloaded, retry later: {exc}")
    elif isinstance(exc, NotReady | BatcherClosed):
        err = RequestError(503, "not_ready", str(exc))
    elif isinstance(exc, TimeoutError):
        message = (
            str(exc)  # names the deadline in seconds
            if isinstance(exc, DeadlineExceeded) and exc.timeout_s is not None
            else "no answer within the service's request timeout"
        )
        err = RequestError(504, "timeout", message)
    elif isinstance(exc, codec.CodecError):
        err = RequestError(
            400,
            "decode_error",
            f"cannot decode the body: {exc}",
            [ErrorDetail(field=exc.field or "<body>", rule=exc.rule, message=exc.reason)],
        )
    else:
        log.error("internal error", exc_info=exc)
        err = RequestError(500, "internal_error", f"internal error: {type(exc).__name__}")
    return err.status, err.body()


class Metrics:
    """The service's Prometheus metrics (one registry per engine) and the batch observer."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "sqpd_requests", "Requests answered", ["transport", "operation", "status"],
            registry=r,
        )  # fmt: skip
        self.latency = Histogram(
            "sqpd_request_seconds", "Time from a request's arrival to its answer, seconds",
            ["transport", "operation"], registry=r,
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10),
        )  # fmt: skip
        self.batch_size = Histogram(
            "sqpd_batch_size", "Requests per model call", ["operation"], registry=r,
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
        )  # fmt: skip
        self.queue_time = Histogram(
            "sqpd_queue_seconds", "Time requests wait in the batcher queue, seconds",
            ["operation"], registry=r,
            buckets=(0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5, 1),
        )  # fmt: skip
        self.compute_time = Histogram(
            "sqpd_compute_seconds", "Model call time per batch, seconds", ["operation"],
            registry=r,
            buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5),
        )  # fmt: skip
        self.expired_requests = Counter(
            "sqpd_expired_requests", "Requests dropped unrun: their deadline passed in the queue",
            ["operation"], registry=r,
        )  # fmt: skip
        self.cancelled_requests = Counter(
            "sqpd_cancelled_requests", "Requests whose running work stopped at their deadline, "
            "between steps", ["operation"], registry=r,
        )  # fmt: skip
        self.isolated_groups = Counter(
            "sqpd_isolated_batches", "Model calls that failed as a whole, their requests then "
            "rerun one by one (an internal error; wrong input fails alone)", ["operation"],
            registry=r,
        )  # fmt: skip
        self.queue_depth = Gauge("sqpd_queue_depth", "Requests waiting", registry=r)
        self.ready = Gauge("sqpd_ready", "1 when the models are loaded and warm", registry=r)

    # BatchObserver
    def batch(self, operation: str, size: int, compute_s: float) -> None:
        self.batch_size.labels(operation).observe(size)
        self.compute_time.labels(operation).observe(compute_s)

    def queued(self, operation: str, queue_s: float) -> None:
        self.queue_time.labels(operation).observe(queue_s)

    def expired(self, operation: str, queue_s: float) -> None:
        self.expired_requests.labels(operation).inc()
        self.queue_time.labels(operation).observe(queue_s)

    def depth(self, depth: int) -> None:
        self.queue_depth.set(depth)

    def isolated(self, operation: str, size: int) -> None:
        self.isolated_groups.labels(operation).inc()

    def answered(self, transport: str, operation: str, status: int, seconds: float) -> None:
        self.requests.labels(transport, operation, str(status)).inc()
        self.latency.labels(transport, operation).observe(seconds)


def default_core(settings: Settings) -> ModelCore:
    """The core with the models of ``settings.models_dir`` (or the bundled ones)."""
    return ModelCore.load(
        settings.models_dir,
        settings.repulsion,
        measurement=settings.measurement,
        table_z=settings.table_z,
        segmenter=settings.segmenter,
        max_objects=settings.max_objects,
        max_work=settings.max_work,
    )


def _settle(future: Future[WireModel], outcome: WireModel | BaseException) -> None:
    """Answer ``future`` unless it is answered or cancelled already (the deadline timer, the
    batcher and a caller's cancel race to settle it; the first one wins)."""
    with contextlib.suppress(InvalidStateError):
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)


class Engine:
    """Core + batcher + deadline timer + metrics; started once per process by the app's
    lifespan.

    Args:
        settings: the service settings.
        core_factory: builds the core (loading checkpoints); runs in a background thread so
            that ``/livez`` answers while the models load and warm up.
    """

    def __init__(self, settings: Settings, core_factory: CoreFactory | None = None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self._core_factory = core_factory or default_core
        self.core: ModelCore | None = None
        self.load_error: str | None = None
        self._ready = threading.Event()
        self._loader: threading.Thread | None = None
        self.batcher = MicroBatcher(
            self._handle,
            max_batch_size=settings.max_batch_size,
            max_delay_s=settings.max_delay_ms / 1000.0,
            queue_size=settings.queue_size,
            observer=self.metrics,
            on_start=lambda: set_torch_threads(settings.torch_threads),
        )
        self._deadlines = DeadlineTimer()
        self._context = {
            "max_points": settings.max_points,
            "max_objects": settings.max_objects,
            "max_pushes": settings.max_pushes,
            "max_plan_candidates": settings.max_plan_candidates,
            "max_plan_horizon": settings.max_plan_horizon,
        }
        self.limits = codec.Limits(max_bytes=settings.max_body_bytes)

    # ---------------------------------------------------------------------- lifecycle

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def start(self) -> None:
        """Set torch threads, start the batcher, load and warm the core in the background."""
        set_torch_threads(self.settings.torch_threads)
        self.batcher.start()
        self._loader = threading.Thread(target=self._load, name="sqpd-loader", daemon=True)
        self._loader.start()

    def _load(self) -> None:
        start = time.perf_counter()
        try:
            core = self._core_factory(self.settings)
            core.warm_up()
        except Exception as exc:
            log.exception("loading the models failed")
            self.load_error = f"{type(exc).__name__}: {exc}"
            return
        self.core = core
        self._ready.set()
        self.metrics.ready.set(1)
        log.info("models loaded and warm in %.2f s", time.perf_counter() - start)

    def models(self) -> ModelsResponse:
        """Every model, loaded or not (``GET /v1/models`` and the Zenoh ``models`` queryable);
        none while the core is loading."""
        core = self.core
        return ModelsResponse(models=core.model_infos() if core is not None else [])

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._ready.wait(timeout)

    def stop(self) -> None:
        self.batcher.stop()
        self._deadlines.close()

    # ------------------------------------------------------------------- request path

    def _handle(
        self, operation: str, requests: Sequence[Any], deadlines: Sequence[float | None]
    ) -> Sequence[Any]:
        if self.core is None:
            raise NotReady("the models are still loading")
        deadline = Deadline.of(deadlines)
        # At the last deadline of the group every caller has given up: stop its work.
        latest = deadline.latest
        timer = self._deadlines.schedule(latest, deadline.stop) if math.isfinite(latest) else None
        try:
            if operation == "plan":
                return plan_requests(self.core, requests, deadline)
            return self.core.run(operation, requests, deadline)
        finally:
            if timer is not None:
                timer.cancel()

    def stuck(self) -> str | None:
        """Why the worker counts as stuck (still in a model call ``watchdog_grace_s`` after its
        group's deadline), or None."""
        group = self.batcher.overdue(self.settings.watchdog_grace_s)
        if group is None or group.deadline is None:
            return None
        now = time.perf_counter()
        return (
            f"the model worker is stuck: a {group.operation} call of {group.size} requests has "
            f"run {now - group.started:.1f} s, {now - group.deadline:.1f} s past its deadline"
        )

    def decode(self, body: bytes, media: str) -> Any:
        """Body bytes → plain data (CodecError → 400 RequestError)."""
        try:
            return codec.decode(body, media, self.limits)
        except codec.CodecError as exc:
            raise RequestError(
                400,
                "decode_error",
                f"cannot decode the {media} body: {exc}",
                [ErrorDetail(field=exc.field or "<body>", rule=exc.rule, message=exc.reason)],
            ) from None

    def validate(self, operation: str, data: Any) -> WireModel:
        """Plain data → the operation's validated request (422 RequestError naming fields)."""
        model = REQUEST_MODELS.get(operation)
        if model is None:
            raise RequestError(404, "not_found", f"unknown operation {operation!r}")
        try:
            request = model.model_validate(data, context=self._context)
        except ValidationError as exc:
            errors = exc.errors(include_url=False, include_context=False, include_input=False)
            details = error_details(list(errors))
            summary = "; ".join(f"{d.field}: {d.message}" for d in details[:5])
            raise RequestError(
                422, "validation_error", f"invalid request: {summary}", details
            ) from None
        over = self.over_budget(request)
        if over is not None:
            raise over
        return request

    def over_budget(self, request: WireModel) -> RequestError | None:
        """The 422 ``work_budget`` of a GT-path request over ``max_work`` (the R path is
        checked by the core once its objects are recognised)."""
        objects = getattr(request, "objects", None)
        if not objects:
            return None
        pushes = getattr(request, "pushes", None)
        steps, field = (len(pushes), "pushes") if pushes is not None else (1, "objects")
        sizes = [o.shape.size for o in objects]
        voxel = self.settings.measurement.voxel_size
        return budget.check(sizes, steps, voxel, self.settings.max_work, field)

    def parse(self, operation: str, body: bytes, media: str) -> WireModel:
        return self.validate(operation, self.decode(body, media))

    def submit(
        self,
        operation: str,
        request: WireModel,
        timeout_s: float | None = None,
        *,
        since: float | None = None,
    ) -> Future[WireModel]:
        """Queue a validated request; the future gives the response with ``timing_ms`` set.

        The request's deadline is ``timeout_s`` (``settings.request_timeout_s`` when None)
        after ``since`` (the :func:`time.perf_counter` instant the transport received the
        request; now when None). Past it the batcher drops the request unrun, and the future
        raises :class:`DeadlineExceeded` even while the request is still queued or running.
        Cancelling the future drops the request if it has not run yet.

        Raises:
            NotReady, QueueFull, BatcherClosed (all 503); DeadlineExceeded (504) when the
            deadline has passed already.
        """
        if not self.ready:
            raise NotReady(
                "the models are still loading" if self.load_error is None
                else f"the models failed to load: {self.load_error}"
            )  # fmt: skip
        timeout = self.settings.request_timeout_s if timeout_s is None else timeout_s
        arrived = time.perf_counter() if since is None else since
        deadline = arrived + timeout
        if deadline <= time.perf_counter():
            raise DeadlineExceeded(time.perf_counter() - arrived, timeout)
        inner = self.batcher.submit(operation, request, deadline)
        outer: Future[WireModel] = Future()

        def expire() -> None:
            _settle(outer, DeadlineExceeded(time.perf_counter() - arrived, timeout))

        def done(f: Future[Completed]) -> None:
            if f.cancelled():
                outer.cancel()
                return
            exc = f.exception()
            if isinstance(exc, Cancelled):
                self.metrics.cancelled_requests.labels(operation).inc()
            if isinstance(exc, DeadlineExceeded | Cancelled):
                expire()  # dropped unrun or stopped at the deadline: the timer's error
            elif exc is not None:
                _settle(outer, exc)
            else:
                c = f.result()
                timing = Timing(queue=1e3 * c.queue_s, compute=1e3 * c.compute_s)
                update = {"timing_ms": timing, "batch_size": c.batch_size}
                _settle(outer, c.value.model_copy(update=update))

        timer = self._deadlines.schedule(deadline, expire)

        def finished(f: Future[WireModel]) -> None:
            timer.cancel()  # answered: the timer entry lets go of the future at once
            if f.cancelled():
                inner.cancel()

        outer.add_done_callback(finished)
        inner.add_done_callback(done)
        return outer
