"""The Zenoh side: the operations as queryables and a stream mode, on the shared engine.

- Queryables ``<prefix>/predict``, ``/repulse``, ``/recognize``, ``/rollout``, ``/plan``
  (default prefix ``sqpd/v1``): the query payload is a msgpack request; the answer is a
  msgpack response (``reply``) or a msgpack :class:`~sqpd.client.schema.ErrorBody`
  (``reply_err``). ``<prefix>/models`` (no payload) answers the ``ModelsResponse`` of
  ``GET /v1/models``.
- Stream mode: the service subscribes to ``<prefix>/scenes/*`` (the last chunk names the robot;
  payload a msgpack ``PredictRequest``) and publishes each answer (a ``PredictResponse`` or an
  ``ErrorBody``; tell them apart by the top-level ``error`` key) on
  ``<prefix>/predictions/<robot>``.

Zenoh callbacks only check the payload's size and the token and offer the query or sample to
the bounded :class:`~sqpd.service.zenoh_intake.Intake` (no blocking work or Zenoh calls inside
them); its workers decode and validate, submit to the micro-batcher, and the batcher's
completion hands the reply back to them. Every query gets exactly one reply, then it is
dropped (a query is answered when its object is dropped).

Authentication (``auth_token`` set): a query or stream scene carries the token as its
attachment (:mod:`sqpd.client.zenoh_auth`); a query without it, or with another, gets the 401
``unauthorized`` error reply, and such a scene is dropped. Answers (replies and published
predictions) then carry an HMAC of their key and payload as attachment, so that clients can
refuse spoofed ones.

Bounded intake: the session's ``transport/link/rx/max_message_size`` is the body cap (plus
64 KiB of headroom); a payload over the cap still gets the 413 ``payload_too_large`` error
reply (measured with eclipse-zenoh 1.10.2: the session dropped every 40 MB message over a 16 MB
cap, but let some messages a few MB over a 1 MB cap through).
At most ``zenoh_queue_size`` queries and scenes, ``zenoh_queue_bytes`` payload bytes, are in
flight; beyond, the 503 ``overloaded`` error reply (or, for a scene, the error published).

Deadlines: the engine's, as on HTTP, counted from the callback (time spent waiting for a worker
counts). A query not answered within ``request_timeout_s`` gets an error reply with the 504
``timeout`` body (a request still queued then is dropped unrun, a running one stops between
steps); a stream sample publishes it.

Sessions: :mod:`sqpd.service.zenoh_session` (peer mode on loopback by default; client mode
against a router; TLS and access control from ``zenoh_config_file``); :func:`open_session`
opens it (``sqpd serve`` calls it before it starts and hands the session to the app) and turns
Zenoh's errors into a one-line :class:`ZenohStartError`.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future
from typing import Any

from sqpd.client import codec
from sqpd.client.registry import OPERATIONS
from sqpd.client.schema import WireModel
from sqpd.client.zenoh_auth import sign
from sqpd.service import replica
from sqpd.service.auth import token_matches
from sqpd.service.engine import Engine, RequestError, error_body
from sqpd.service.settings import Settings
from sqpd.service.zenoh_intake import Intake
from sqpd.service.zenoh_session import ZenohStartError, open_session, zenoh_config

log = logging.getLogger(__name__)

ENCODING = codec.MSGPACK
#: The queryable that lists the models (no batching, no payload).
MODELS = "models"


def _zbytes(value: Any) -> bytes | None:
    return None if value is None else bytes(value.to_bytes())


def _size(carrier: Any) -> int:
    payload = carrier.payload
    return 0 if payload is None else len(payload)


class ZenohServer:
    """Queryables and stream subscriber over one Zenoh session, answering through ``engine``."""

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.prefix = settings.zenoh_prefix.rstrip("/")
        self._token = (
            settings.auth_token.get_secret_value() if settings.auth_token is not None else None
        )
        self._session: Any = None
        self._declared: list[Any] = []
        self._intake: Intake | None = None
        self._closing = False
        self._announcement: replica.Announcement | None = None

    def start(self, session: Any = None) -> None:
        """Declare the queryables and the stream subscriber on ``session`` (this server closes
        it at :meth:`stop`), or on a session it opens (:func:`open_session`) when None."""
        self._session = session if session is not None else open_session(self.settings)
        s = self.settings
        self._intake = Intake(s.zenoh_workers, s.zenoh_queue_size, s.zenoh_queue_bytes,
                              reject_bytes=2 * s.max_body_bytes)  # fmt: skip
        # One of several replicas declares complete queryables: see sqpd.service.replica.
        complete = {"complete": True} if s.replica_id is not None else {}
        for operation in (*OPERATIONS, MODELS):
            callback = self._query_callback(operation)
            for key in replica.queryable_keys(s, operation):
                self._declared.append(self._session.declare_queryable(key, callback, **complete))
        self._declared.append(
            self._session.declare_subscriber(f"{self.prefix}/scenes/*", self._on_sample)
        )
        if s.replica_id is not None:
            self._announcement = replica.Announcement(
                self._session, s, self.engine.wait_ready
            ).start()
        where = s.zenoh_listen if s.zenoh_mode == "peer" else s.zenoh_connect
        log.info(
            "zenoh %s session on %s serving %s/*%s%s",
            s.zenoh_mode, ", ".join(where) or "scouted peers", self.prefix,
            f" as replica {s.replica_id}" if s.replica_id else "",
            "" if self._token else " (no token: any peer may query)",
        )  # fmt: skip

    def stop(self) -> None:
        self._closing = True
        if self._announcement is not None:
            self._announcement.stop()
        for entity in self._declared:
            try:
                entity.undeclare()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        if self._intake is not None:
            self._intake.close()
        if self._session is not None:
            self._session.close()
            self._session = None

    # -------------------------------------------------------------------- callbacks

    def _refusal(self, size: int, attachment: Any) -> RequestError | None:
        """Why a query or scene is refused before any work (size, token), or None."""
        cap = self.settings.max_body_bytes
        if size > cap:
            return RequestError(
                413, "payload_too_large", f"payload of {size} bytes exceeds the cap of {cap} bytes"
            )
        if self._token is not None and not token_matches(_zbytes(attachment), self._token):
            return RequestError(
                401, "unauthorized", "a valid token is needed as the query's attachment"
            )
        return None

    def _overloaded(self) -> RequestError:
        s = self.settings
        return RequestError(
            503, "overloaded",
            f"overloaded, retry later: {s.zenoh_queue_size} Zenoh requests or "
            f"{s.zenoh_queue_bytes} payload bytes in flight",
        )  # fmt: skip

    def _query_callback(self, operation: str) -> Any:
        def callback(query: Any) -> None:
            # Only checks and a hand-off here: no blocking work, no Zenoh calls in a callback.
            start = time.perf_counter()
            intake = self._intake
            if intake is None or self._closing:
                return
            size = _size(query)
            refusal = self._refusal(size, query.attachment)
            if refusal is None and intake.admit(size):
                intake.run(lambda: self._serve_query(operation, query, start, size))
                return
            error = refusal or self._overloaded()
            intake.refuse(lambda: self._reply(query, operation, start, error), size)

        return callback

    def _on_sample(self, sample: Any) -> None:
        start = time.perf_counter()
        intake = self._intake
        if intake is None or self._closing:
            return
        size = _size(sample)
        refusal = self._refusal(size, sample.attachment)
        if refusal is not None:  # not answered: an unauthenticated peer may not publish
            self.engine.metrics.answered("zenoh-stream", "predict", refusal.status, 0.0)
            return
        out_key = self._out_key(sample)
        if intake.admit(size):
            intake.run(lambda: self._serve_sample(sample, out_key, start, size))
            return
        error = self._overloaded()
        intake.refuse(lambda: self._publish(out_key, start, error), size)

    def _hand_off(self, work: Any) -> None:
        if self._intake is not None:
            self._intake.run(work)

    # ---------------------------------------------------------------------- workers

    def _payload(self, carrier: Any) -> bytes:
        payload = carrier.payload
        return b"" if payload is None else bytes(payload.to_bytes())

    def _serve_query(self, operation: str, query: Any, start: float, size: int) -> None:
        """Parse and submit one admitted query that arrived at ``start`` (the deadline counts
        from it); its ``size`` bytes of budget are released once it is answered."""
        if operation == MODELS:
            self._reply(query, operation, start, self.engine.models(), size)
            return
        try:
            request = self.engine.parse(operation, self._payload(query), ENCODING)
            future = self.engine.submit(operation, request, since=start)
        except Exception as exc:
            self._reply(query, operation, start, exc, size)
            return
        future.add_done_callback(
            lambda f: self._hand_off(lambda: self._reply_future(query, operation, start, f, size))
        )

    def _reply_future(
        self, query: Any, operation: str, start: float, future: Future[WireModel], size: int
    ) -> None:
        try:
            result: WireModel | BaseException = future.result(timeout=0)
        except BaseException as exc:
            result = exc
        self._reply(query, operation, start, result, size)

    def _signature(self, key: str, payload: bytes) -> bytes | None:
        return None if self._token is None else sign(self._token, key, payload)

    def _reply(
        self,
        query: Any,
        operation: str,
        start: float,
        result: WireModel | BaseException,
        admitted: int | None = None,
    ) -> None:
        status = 200
        try:
            if isinstance(result, BaseException):
                status, body = error_body(result)
                query.reply_err(codec.encode(body, ENCODING), encoding=ENCODING)
            else:
                payload = codec.encode(result, ENCODING)
                key = str(query.key_expr)
                query.reply(query.key_expr, payload, encoding=ENCODING,
                            attachment=self._signature(key, payload))  # fmt: skip
        except Exception as exc:
            status = 500
            log.warning("zenoh reply failed", exc_info=exc)
            try:
                _, body = error_body(exc)
                query.reply_err(codec.encode(body, ENCODING), encoding=ENCODING)
            except Exception:
                log.debug("zenoh error reply failed", exc_info=True)
        finally:
            query.drop()
            if admitted is not None and self._intake is not None:
                self._intake.release(admitted)
            self.engine.metrics.answered("zenoh", operation, status, time.perf_counter() - start)

    def _out_key(self, sample: Any) -> str:
        robot = str(sample.key_expr).rsplit("/", 1)[-1]
        return f"{self.prefix}/predictions/{robot}"

    def _serve_sample(self, sample: Any, out_key: str, start: float, size: int) -> None:
        """Parse and submit one admitted stream sample that arrived at ``start``."""
        try:
            request = self.engine.parse("predict", self._payload(sample), ENCODING)
            future = self.engine.submit("predict", request, since=start)
        except Exception as exc:
            self._publish(out_key, start, exc, size)
            return
        future.add_done_callback(
            lambda f: self._hand_off(lambda: self._publish_future(out_key, start, f, size))
        )

    def _publish_future(self, key: str, start: float, future: Future[WireModel], size: int) -> None:
        try:
            result: WireModel | BaseException = future.result(timeout=0)
        except BaseException as exc:
            result = exc
        self._publish(key, start, result, size)

    def _publish(
        self, key: str, start: float, result: WireModel | BaseException, admitted: int | None = None
    ) -> None:
        status = 200
        if isinstance(result, BaseException):
            status, body = error_body(result)
            payload = codec.encode(body, ENCODING)
        else:
            payload = codec.encode(result, ENCODING)
        session = self._session
        try:
            if session is not None:
                session.put(key, payload, encoding=ENCODING,
                            attachment=self._signature(key, payload))  # fmt: skip
        except Exception:
            status = 500
            log.warning("zenoh publish on %s failed", key, exc_info=True)
        finally:
            if admitted is not None and self._intake is not None:
                self._intake.release(admitted)
        self.engine.metrics.answered("zenoh-stream", "predict", status, time.perf_counter() - start)


__all__ = ["RequestError", "ZenohServer", "ZenohStartError", "open_session", "zenoh_config"]
