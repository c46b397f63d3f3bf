"""Zenoh client of the sqpd service: the operations over its queryables and the stream mode.

- Queryables ``<prefix>/predict``, ``/repulse``, ``/recognize``, ``/rollout`` (default prefix
  ``sqpd/v1``): msgpack requests (point clouds as binary float32 arrays), msgpack answers;
  error replies carry the service's :class:`~sqpd.client.schema.ErrorBody` and raise
  :class:`~sqpd.client.http.SqpdError` exactly as over HTTP.
- ``models``: the service declares no Zenoh queryable for it, so :meth:`ZenohClient.models`
  asks the HTTP endpoint ``GET /v1/models`` at ``http_url`` (raises without one).
- Stream mode: :meth:`ZenohClient.publish_scene` puts a ``PredictRequest`` on
  ``<prefix>/scenes/<robot>``; :meth:`ZenohClient.subscribe_predictions` receives the answers
  (``PredictResponse`` or the error) from ``<prefix>/predictions/<robot>``.

Sessions: peer mode on loopback by default (multicast and gossip scouting off, explicit
``connect`` endpoints, no listener), client mode against a ``zenohd`` router with
``mode="client"``. Units: metres, radians, quaternions (x, y, z, w), the request's frame.
"""

from __future__ import annotations

import json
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
    retry_wait,
)
from sqpd.client._operations import SyncOperations
from sqpd.client.schema import (
    ErrorBody,
    ModelsResponse,
    Operation,
    PredictRequest,
    PredictResponse,
    WireModel,
)

__all__ = ["DEFAULT_PREFIX", "Subscription", "ZenohClient", "open_session"]

DEFAULT_PREFIX = "sqpd/v1"
R = TypeVar("R", bound=WireModel)
PredictionCallback = Callable[[str, "PredictResponse | SqpdError"], None]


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
    arrival order (never on a Zenoh thread, so it may block or call Zenoh). ``close()`` it."""

    def __init__(self, subscriber: Any, worker: threading.Thread, inbox: queue.Queue[Any]):
        self._subscriber = subscriber
        self._worker = worker
        self._inbox = inbox
        self._closed = False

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
        http_url: the service's HTTP URL, used by :meth:`models` only.
        token: bearer token for the HTTP fallback of :meth:`models`.
        session: an open Zenoh session to use instead (not closed by :meth:`close`).
        config_file: a Zenoh JSON5 configuration (TLS, access control) read first.
        sleep: how to wait between attempts (``time.sleep``; inject for tests).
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
        http_url: str | None = None,
        token: str | None = None,
        session: Any = None,
        config_file: str | None = None,
        sleep: Sleep = time.sleep,
    ) -> None:
        self.prefix = prefix.rstrip("/")
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self.validate = validate
        self.http_url = http_url
        self.token = token
        self.sleep = sleep
        self._own = session is None
        self.session = (
            session if session is not None
            else open_session(endpoints, mode, config_file=config_file)
        )  # fmt: skip
        self._subscriptions: list[Subscription] = []

    def close(self) -> None:
        """Close the subscriptions and (when the client opened it) the session."""
        for sub in self._subscriptions:
            sub.close()
        self._subscriptions.clear()
        if self._own:
            self.session.close()

    def __enter__(self) -> ZenohClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------- queries

    def _query_once(self, key: str, payload: bytes, model: type[R], attempt: int) -> R:
        start = time.monotonic()
        replies = list(
            self.session.get(key, payload=payload, encoding=codec.MSGPACK, timeout=self.timeout)
        )
        if not replies:
            waited = time.monotonic() - start
            if waited < 0.9 * self.timeout:
                raise SqpdError(None, "connection_error",
                                f"no queryable answered on {key!r} (is the service up?)",
                                attempts=attempt + 1)  # fmt: skip
            raise SqpdError(None, "timeout", f"no reply on {key!r} within {self.timeout} s",
                            attempts=attempt + 1)  # fmt: skip
        reply = replies[0]
        if reply.ok is not None:
            return parse_response(model, bytes(reply.ok.payload.to_bytes()), codec.MSGPACK,
                                  attempt + 1)  # fmt: skip
        data = bytes(reply.err.payload.to_bytes())
        raise SqpdError.from_payload(None, data, codec.MSGPACK, attempt + 1)

    def _query(self, operation: Operation, payload: bytes, model: type[R]) -> R:
        key = f"{self.prefix}/{operation}"
        attempt = 0
        while True:
            try:
                return self._query_once(key, payload, model, attempt)
            except SqpdError as error:
                wait = retry_wait(self.retry, error, attempt)
            self.sleep(wait)
            attempt += 1

    def _op(
        self, operation: Operation, request: Any, fields: Mapping[str, Any], model: type[R]
    ) -> R:
        body = request_body(operation, request, fields, self.validate, codec.MSGPACK)
        return self._query(operation, body, model)

    def models(self) -> ModelsResponse:
        """The service's models. The Zenoh server declares no models queryable, so this asks
        ``GET /v1/models`` at ``http_url``.

        Raises:
            SqpdError: ``not_found`` when the client has no ``http_url``.
        """
        if self.http_url is None:
            raise SqpdError(None, "not_found",
                            "the service has no Zenoh models queryable: pass http_url= to ask "
                            "GET /v1/models")  # fmt: skip
        from sqpd.client.http import SqpdClient

        with SqpdClient(self.http_url, token=self.token, timeout=self.timeout,
                        retry=self.retry, sleep=self.sleep) as client:  # fmt: skip
            return client.models()

    # -------------------------------------------------------------------- stream

    def publish_scene(
        self, robot: str, request: PredictRequest | Mapping[str, Any] | None = None, **fields: Any
    ) -> None:
        """Put a scene on ``<prefix>/scenes/<robot>`` (a ``PredictRequest``, or its keyword
        fields as :meth:`predict`); the answer arrives on ``<prefix>/predictions/<robot>``."""
        if not robot or "/" in robot or "*" in robot:
            raise ValueError(f"robot must be one key chunk without '/' or '*', got {robot!r}")
        body = request_body("predict", request, fields, self.validate, codec.MSGPACK)
        self.session.put(f"{self.prefix}/scenes/{robot}", body, encoding=codec.MSGPACK)

    def subscribe_predictions(self, robot: str, callback: PredictionCallback) -> Subscription:
        """Call ``callback(robot, answer)`` for every answer published for ``robot`` (``"*"``
        for every robot): a :class:`PredictResponse`, or a :class:`SqpdError` carrying the
        service's error body. The callback runs on the subscription's worker thread."""
        inbox: queue.Queue[Any] = queue.Queue()

        def on_sample(sample: Any) -> None:  # a Zenoh thread: hand off only
            inbox.put((str(sample.key_expr), bytes(sample.payload.to_bytes())))

        def work() -> None:
            while (item := inbox.get()) is not None:
                key, payload = item
                callback(key.rsplit("/", 1)[-1], _prediction(payload))

        worker = threading.Thread(target=work, name=f"sqpd-zenoh-sub-{robot}", daemon=True)
        worker.start()
        subscriber = self.session.declare_subscriber(
            f"{self.prefix}/predictions/{robot}", on_sample
        )
        sub = Subscription(subscriber, worker, inbox)
        self._subscriptions.append(sub)
        return sub


def _prediction(payload: bytes) -> PredictResponse | SqpdError:
    """A stream answer: the PredictResponse, or the error (told apart by an ``error`` key)."""
    try:
        data = codec.decode(payload, codec.MSGPACK)
    except codec.CodecError as exc:
        return SqpdError(None, "bad_response", f"cannot decode a stream answer: {exc}")
    if isinstance(data, dict) and "error" in data:
        try:
            return SqpdError.from_body(ErrorBody.model_validate(data))
        except ValueError as exc:
            return SqpdError(None, "bad_response", f"unreadable error answer: {exc}")
    try:
        return PredictResponse.model_validate(data)
    except ValueError as exc:
        return SqpdError(None, "bad_response", f"unreadable PredictResponse: {exc}")
