"""Zenoh client of the sqpd service: the operations over its queryables and the stream mode.

- Queryables ``<prefix>/predict``, ``/repulse``, ``/recognize``, ``/rollout`` (default prefix
  ``sqpd/v1``): msgpack requests (point clouds as binary float32 arrays), msgpack answers;
  error replies carry the service's :class:`~sqpd.client.schema.ErrorBody` and raise
  :class:`~sqpd.client.http.SqpdError` exactly as over HTTP.
- ``models``: the queryable ``<prefix>/models`` (no payload), the answer of ``GET /v1/models``.
- Stream mode: :meth:`ZenohClient.publish_scene` puts a ``PredictRequest`` on
  ``<prefix>/scenes/<robot>``; :meth:`ZenohClient.subscribe_predictions` receives the answers
  (``PredictResponse`` or the error) from ``<prefix>/predictions/<robot>``.

Authentication: with ``token``, every query and published scene carries it as its attachment,
and only answers signed with it are accepted (:mod:`sqpd.client.zenoh_auth`): a reply that is
not is skipped (none left: ``SqpdError`` ``bad_response``), a stream sample that is not, or that
cannot be read, is counted and reported (:attr:`Subscription.malformed`, ``on_malformed``)
instead of reaching the callback; the subscription's thread survives both, and a callback that
raises.

Replicas (:mod:`sqpd.client.replicas`): the client watches the replicas' liveliness tokens
(``<prefix>/replica/<id>``) and sends each query to the live replica with the fewest queries
outstanding, on that replica's own key; a query without a reply or past its timeout is sent
once more, at once, to another replica; :meth:`ZenohClient.delivery` says which replica
answered, :attr:`ZenohClient.metrics` counts per replica. Without tokens every query goes to
``<prefix>/<op>`` as before.

Sessions: peer mode on loopback by default (multicast and gossip scouting off, explicit
``connect`` endpoints, no listener), client mode against a ``zenohd`` router with
``mode="client"``. Units: metres, radians, quaternions (x, y, z, w), the request's frame.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, TypeVar

import zenoh

from sqpd.client import codec
from sqpd.client._common import (
    RetryPolicy,
    Sleep,
    SqpdError,
    parse_response,
    request_body,
)
from sqpd.client._operations import SyncOperations
from sqpd.client.registry import Operation
from sqpd.client.replicas import (
    IDEMPOTENT_OPERATIONS,
    ClientMetrics,
    Delivery,
    ReplicaSet,
    ReplicaWatch,
    delivery_of,
    operation_key,
    record_delivery,
)
from sqpd.client.schema import (
    ErrorBody,
    ModelsResponse,
    PredictRequest,
    PredictResponse,
    WireModel,
)
from sqpd.client.zenoh_auth import token_bytes, verify

__all__ = ["DEFAULT_PREFIX", "Subscription", "ZenohClient", "open_session"]

DEFAULT_PREFIX = "sqpd/v1"
R = TypeVar("R", bound=WireModel)
PredictionCallback = Callable[[str, "PredictResponse | SqpdError"], None]
#: ``on_malformed(robot, error)``: a stream sample that was not a (signed) answer.
MalformedCallback = Callable[[str, SqpdError], None]
log = logging.getLogger(__name__)
#: The payload of Zenoh's own error reply to a query its queryable did not answer in time.
ZENOH_TIMEOUT = b"Timeout"
#: Error codes of a query that got no answer: a replica may be failed over from on them.
UNANSWERED = frozenset({"connection_error", "timeout"})


def open_session(
    endpoints: Sequence[str] = ("tcp/127.0.0.1:7447",),
    mode: Literal["peer", "client"] = "peer",
    listen: Sequence[str] = (),
    multicast: bool = False,
    config_file: str | None = None,
) -> Any:
    """A Zenoh session: ``mode`` ``"peer"`` (default) connecting to ``endpoints`` (and
    listening on ``listen``), or ``"client"`` connecting to a router at ``endpoints``.
    Multicast and gossip scouting are off unless ``multicast``. A JSON5 ``config_file`` (TLS,
    access control) is read first; these arguments go on top."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    if mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(multicast))
    return zenoh.open(conf)


class Subscription:
    """A live subscription; the callback runs on the subscription's own worker thread, in
    arrival order (never on a Zenoh thread, so it may block or call Zenoh). ``close()`` it.

    Attributes:
        received: samples taken from the key.
        malformed: samples that were not answers (undecodable, invalid, unsigned or wrongly
            signed when the client has a token); they never reach the callback.
        callback_errors: times the callback raised (logged; the thread goes on).
    """

    def __init__(self, subscriber: Any, worker: threading.Thread, inbox: queue.Queue[Any]):
        self._subscriber = subscriber
        self._worker = worker
        self._inbox = inbox
        self._closed = False
        self.received = 0
        self.malformed = 0
        self.callback_errors = 0

    def close(self) -> None:
        """Undeclare the subscriber and stop the worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._subscriber.undeclare()
        finally:
            self._inbox.put(None)
            if self._worker is not threading.current_thread():
                self._worker.join(5)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ZenohClient(SyncOperations):
    """The sqpd operations over Zenoh queryables, plus the stream mode.

    Args:
        endpoints: where to connect: the service's peer listen endpoints (peer mode) or the
            router (client mode); ``tcp/127.0.0.1:7447`` by default.
        mode: ``"peer"`` (default) or ``"client"`` (against a router).
        prefix: the service's key prefix (``sqpd/v1``).
        timeout: seconds a query waits for its reply.
        retry: retry policy for 503 ``queue_full`` / ``not_ready`` error replies and for
            queries no queryable answered (``connection_error``).
        validate: validate requests here before sending (default).
        token: the service's bearer token: sent as every query's and scene's attachment, and
            required of every answer's signature (see the module docstring).
        session: an open Zenoh session to use instead (not closed by :meth:`close`).
        config_file: a Zenoh JSON5 configuration (TLS, access control) read first.
        sleep: how to wait between attempts (``time.sleep``; inject for tests).
        replicas: watch the replicas' liveliness tokens and spread requests over them
            (:mod:`sqpd.client.replicas`); without tokens, or with False, every query goes to
            ``<prefix>/<op>``.
        quarantine_s: seconds a replica that left a query unanswered gets no new queries
            while another replica is live.

    Attributes:
        replicas: the live replicas and this client's counts (:attr:`metrics`).
    """

    def __init__(
        self,
        endpoints: Sequence[str] = ("tcp/127.0.0.1:7447",),
        *,
        mode: Literal["peer", "client"] = "peer",
        prefix: str = DEFAULT_PREFIX,
        timeout: float = 30.0,
        retry: RetryPolicy | None = None,
        validate: bool = True,
        token: str | None = None,
        session: Any = None,
        config_file: str | None = None,
        sleep: Sleep = time.sleep,
        replicas: bool = True,
        quarantine_s: float = 3.0,
    ) -> None:
        self.prefix = prefix.rstrip("/")
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self.validate = validate
        self.token = token
        self.sleep = sleep
        self._own = session is None
        self.session = (
            session if session is not None
            else open_session(endpoints, mode, config_file=config_file)
        )  # fmt: skip
        self._subscriptions: list[Subscription] = []
        self.replicas = ReplicaSet(quarantine_s=quarantine_s)
        self._watch = ReplicaWatch(self.session, self.prefix, self.replicas) if replicas else None

    def close(self) -> None:
        """Close the subscriptions and (when the client opened it) the session."""
        for sub in self._subscriptions:
            sub.close()
        self._subscriptions.clear()
        if self._watch is not None:
            self._watch.close()
            self._watch = None
        if self._own:
            self.session.close()

    def __enter__(self) -> ZenohClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------- queries

    def _attachment(self) -> bytes | None:
        return None if self.token is None else token_bytes(self.token)

    def _signed(self, sample: Any) -> bool:
        """Whether an answer comes from a peer holding the token (always, without one)."""
        if self.token is None:
            return True
        attachment = sample.attachment
        raw = None if attachment is None else bytes(attachment.to_bytes())
        return verify(self.token, str(sample.key_expr), bytes(sample.payload.to_bytes()), raw)

    def _query_once(self, key: str, payload: bytes, model: type[R], attempt: int) -> R:
        start = time.monotonic()
        replies = list(
            self.session.get(key, payload=payload, encoding=codec.MSGPACK, timeout=self.timeout,
                             attachment=self._attachment())
        )  # fmt: skip
        if not replies:
            waited = time.monotonic() - start
            if waited < 0.9 * self.timeout:
                raise SqpdError(None, "connection_error",
                                f"no queryable answered on {key!r} (is the service up?)",
                                attempts=attempt + 1)  # fmt: skip
            raise SqpdError(None, "timeout", f"no reply on {key!r} within {self.timeout} s",
                            attempts=attempt + 1)  # fmt: skip
        oks = [r.ok for r in replies if r.ok is not None]
        signed = [ok for ok in oks if self._signed(ok)]
        if signed:
            return parse_response(model, bytes(signed[0].payload.to_bytes()), codec.MSGPACK,
                                  attempt + 1)  # fmt: skip
        errors = [r.err for r in replies if r.err is not None]
        if errors:
            data = bytes(errors[0].payload.to_bytes())
            if data == ZENOH_TIMEOUT:  # Zenoh's own error reply: the queryable did not answer
                raise SqpdError(None, "timeout", f"no reply on {key!r} within {self.timeout} s",
                                attempts=attempt + 1)  # fmt: skip
            raise SqpdError.from_payload(None, data, codec.MSGPACK, attempt + 1)
        raise SqpdError(None, "bad_response",
                        f"no reply on {key!r} carries the service's signature (a peer without "
                        "the token answered)", attempts=attempt + 1)  # fmt: skip

    def _query(self, operation: Operation | Literal["models"], payload: bytes, model: type[R]) -> R:
        """Send one request: to the live replica with the fewest outstanding queries on its own
        key (the shared ``<prefix>/<op>`` when no replica is known), once more at once to
        another replica when it gets no reply or times out, then as the retry policy says
        (which, for replicas, retries a timeout too: every operation is idempotent)."""
        replicas = self.replicas
        failed_over: list[str] = []
        attempt = 0
        while True:
            replica = replicas.pick(frozenset(failed_over)) or replicas.pick()
            key = (
                f"{self.prefix}/{operation}" if replica is None
                else operation_key(self.prefix, replica, operation)
            )  # fmt: skip
            try:
                answer = self._query_once(key, payload, model, attempt)
            except SqpdError as error:
                unanswered = error.code in UNANSWERED
                if replica is not None:
                    replicas.settle(replica, answered=not unanswered)
                if (replica is not None and unanswered and not failed_over
                        and operation in IDEMPOTENT_OPERATIONS
                        and set(replicas.live()) - {replica}):  # fmt: skip
                    failed_over.append(replica)
                    replicas.count(failovers=1)
                    attempt += 1
                    continue
                # A replica's silence is retried like a lost connection (idempotent requests):
                # a router of the mesh may have died with the query, the next one carries it.
                silent = replica is not None and unanswered and operation in IDEMPOTENT_OPERATIONS
                if not (self.retry.should_retry(error, attempt)
                        or (silent and attempt + 1 < self.retry.attempts)):  # fmt: skip
                    replicas.count(failed=1)
                    raise error
                wait = self.retry.delay(attempt)
                self.sleep(wait)
                attempt += 1
                continue
            if replica is None:
                replicas.count(shared=1)
            else:
                replicas.settle(replica, answered=True)
            record_delivery(answer, Delivery(replica, key, attempt + 1, tuple(failed_over)))
            return answer

    @property
    def metrics(self) -> ClientMetrics:
        """This client's counts: queries per replica, failovers, failed requests."""
        return self.replicas.metrics()

    @staticmethod
    def delivery(answer: WireModel) -> Delivery | None:
        """How ``answer`` (returned by this client) was delivered: the replica that answered,
        the key, the attempts, the replicas failed over from (:func:`delivery_of`)."""
        return delivery_of(answer)

    def _op(
        self, operation: Operation, request: Any, fields: Mapping[str, Any], model: type[R]
    ) -> R:
        body = request_body(operation, request, fields, self.validate, codec.MSGPACK)
        return self._query(operation, body, model)

    def models(self) -> ModelsResponse:
        """The service's models (every model, loaded or not), from ``<prefix>/models``."""
        return self._query("models", b"", ModelsResponse)

    # -------------------------------------------------------------------- stream

    def publish_scene(
        self, robot: str, request: PredictRequest | Mapping[str, Any] | None = None, **fields: Any
    ) -> None:
        """Put a scene on ``<prefix>/scenes/<robot>`` (a ``PredictRequest``, or its keyword
        fields as :meth:`predict`); the answer arrives on ``<prefix>/predictions/<robot>``."""
        if not robot or "/" in robot or "*" in robot:
            raise ValueError(f"robot must be one key chunk without '/' or '*', got {robot!r}")
        body = request_body("predict", request, fields, self.validate, codec.MSGPACK)
        self.session.put(f"{self.prefix}/scenes/{robot}", body, encoding=codec.MSGPACK,
                         attachment=self._attachment())  # fmt: skip

    def subscribe_predictions(
        self,
        robot: str,
        callback: PredictionCallback,
        on_malformed: MalformedCallback | None = None,
    ) -> Subscription:
        """Call ``callback(robot, answer)`` for every answer published for ``robot`` (``"*"``
        for every robot): a :class:`PredictResponse`, or a :class:`SqpdError` carrying the
        service's error body. The callback runs on the subscription's worker thread.

        A sample that is no answer (undecodable, invalid, or, with a token, not signed by the
        service) is counted in :attr:`Subscription.malformed` and handed to ``on_malformed``
        (a ``bad_response`` :class:`SqpdError`), never to ``callback``."""
        inbox: queue.Queue[Any] = queue.Queue()

        def on_sample(sample: Any) -> None:  # a Zenoh thread: hand off only
            try:
                inbox.put((str(sample.key_expr), bytes(sample.payload.to_bytes()),
                           self._signed(sample)))  # fmt: skip
            except Exception:  # pragma: no cover - a sample Zenoh itself cannot read
                log.debug("unreadable sample", exc_info=True)

        def work() -> None:
            while (item := inbox.get()) is not None:
                key, payload, signed = item
                sub.received += 1
                answer, bad = _prediction(payload, signed)
                name = key.rsplit("/", 1)[-1]
                target: Callable[[str, Any], None] | None = callback
                if bad:
                    sub.malformed += 1
                    target = on_malformed
                try:
                    if target is not None:
                        target(name, answer)
                except Exception:
                    sub.callback_errors += 1
                    log.exception("a prediction callback raised (the subscription goes on)")

        worker = threading.Thread(target=work, name=f"sqpd-zenoh-sub-{robot}", daemon=True)
        subscriber = self.session.declare_subscriber(
            f"{self.prefix}/predictions/{robot}", on_sample
        )
        sub = Subscription(subscriber, worker, inbox)
        worker.start()
        self._subscriptions.append(sub)
        return sub


def _prediction(payload: bytes, signed: bool = True) -> tuple[PredictResponse | SqpdError, bool]:
    """A stream answer: the PredictResponse, or the error (told apart by an ``error`` key), and
    whether the sample was malformed (no answer of the service: then a ``bad_response``)."""
    if not signed:
        return SqpdError(None, "bad_response", "a stream sample without the service's "
                         "signature (a peer without the token published it)"), True  # fmt: skip
    try:
        data = codec.decode(payload, codec.MSGPACK)
    except codec.CodecError as exc:
        return SqpdError(None, "bad_response", f"cannot decode a stream answer: {exc}"), True
    if isinstance(data, dict) and "error" in data:
        try:
            return SqpdError.from_body(ErrorBody.model_validate(data)), False
        except ValueError as exc:
            return SqpdError(None, "bad_response", f"unreadable error answer: {exc}"), True
    try:
        return PredictResponse.model_validate(data), False
    except ValueError as exc:
        return SqpdError(None, "bad_response", f"unreadable PredictResponse: {exc}"), True
