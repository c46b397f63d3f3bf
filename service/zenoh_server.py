"""The Zenoh side: the four operations as queryables and a stream mode, on the shared engine.

- Queryables ``<prefix>/predict``, ``/repulse``, ``/recognize``, ``/rollout`` (default prefix
  ``sqpd/v1``): the query payload is a msgpack request; the answer is a msgpack response
  (``reply``) or a msgpack :class:`~sqpd.client.schema.ErrorBody` (``reply_err``).
- Stream mode: the service subscribes to ``<prefix>/scenes/*`` (the last chunk names the robot;
  payload a msgpack ``PredictRequest``) and publishes each answer (a ``PredictResponse`` or an
  ``ErrorBody``; tell them apart by the top-level ``error`` key) on
  ``<prefix>/predictions/<robot>``.

Zenoh callbacks only hand the query or sample to a worker pool (no blocking work or Zenoh calls
inside them); workers decode and validate, submit to the micro-batcher, and the batcher's
completion hands the reply back to the pool. Every query gets exactly one reply, then it is
dropped (a query is answered when its object is dropped).

Deadlines: the engine's, as on HTTP, counted from the callback (time spent waiting for a worker
counts). A query not answered within ``request_timeout_s`` gets an error reply with the 504
``timeout`` body (a request still queued then is dropped unrun); a stream sample publishes it.

Sessions: peer mode on loopback by default (multicast scouting off, explicit
``tcp/127.0.0.1`` endpoints); client mode against a ``zenohd`` router via ``zenoh_mode`` and
``zenoh_connect``. TLS and access control are Zenoh configuration: pass a JSON5 file as
``zenoh_config_file`` (``transport/link/tls``, ``access_control``) and use ``tls/`` endpoints.
:func:`open_session` opens the session (``sqpd serve`` calls it before it starts and hands the
session to the app) and turns Zenoh's errors into a one-line :class:`ZenohStartError`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import zenoh

from sqpd.client import codec
from sqpd.client.schema import OPERATIONS, WireModel
from sqpd.service.engine import Engine, RequestError, error_body
from sqpd.service.settings import Settings

log = logging.getLogger(__name__)

ENCODING = codec.MSGPACK


def zenoh_config(settings: Settings) -> Any:
    """A ``zenoh.Config`` from the settings (file first, explicit settings on top)."""
    conf = (
        zenoh.Config.from_file(str(settings.zenoh_config_file))
        if settings.zenoh_config_file is not None
        else zenoh.Config()
    )
    conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    if settings.zenoh_mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    conf.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
    multicast = json.dumps(settings.zenoh_multicast_scouting)
    conf.insert_json5("scouting/multicast/enabled", multicast)
    conf.insert_json5("scouting/gossip/enabled", multicast)
    return conf


class ZenohStartError(RuntimeError):
    """The Zenoh session cannot open; the message (one line) names the endpoint, the cause and
    the flags that change them."""


_RUST_LOCATION = re.compile(r"\s*at /\S+\.rs:\d+\.?")
_CONFIG_MESSAGE = re.compile(r'msg: "(.+?)"')
_LISTEN_FAILED = re.compile(r"bound to (?P<endpoint>\S+?): \[\S+: (?P<reason>[^(\]]+)")


def _start_error(settings: Settings, exc: Exception) -> ZenohStartError:
    """A one-line :class:`ZenohStartError` from Zenoh's error text (Rust source locations cut)."""
    text = " ".join(_RUST_LOCATION.sub("", str(exc)).split())
    listen = _LISTEN_FAILED.search(text)
    if listen is not None:
        reason = listen["reason"].strip().lower().replace("already in use", "in use")
        return ZenohStartError(
            f"Zenoh cannot listen on {listen['endpoint']} ({reason}); "
            "pass --zenoh-listen ENDPOINT or --no-zenoh"
        )
    if text.startswith("Unable to connect"):
        where = ", ".join(settings.zenoh_connect) or "any scouted router"
        return ZenohStartError(
            f"Zenoh cannot connect to {where} (is the router up?); "
            "pass --zenoh-connect ENDPOINT or --no-zenoh"
        )
    config = _CONFIG_MESSAGE.search(text)
    if config is not None:
        return ZenohStartError(f"invalid Zenoh configuration: {config[1]}; pass --no-zenoh")
    return ZenohStartError(f"the Zenoh session cannot open: {text}; pass --no-zenoh")


def open_session(settings: Settings) -> Any:
    """Open the service's Zenoh session; in client mode retry while the router is not up yet
    (10 s).

    Raises:
        ZenohStartError: the session cannot open (a listen endpoint in use or not on this
            machine, no router reachable, an invalid configuration).
    """
    attempts = 20 if settings.zenoh_mode == "client" else 1
    for attempt in range(attempts):
        try:
            return zenoh.open(zenoh_config(settings))
        except Exception as exc:
            error = _start_error(settings, exc)
            if attempt == attempts - 1 or "cannot connect" not in str(error):
                raise error from None
            level = logging.INFO if attempt == 0 else logging.DEBUG
            log.log(level, "zenoh router not reachable yet, retrying for %.0f s", attempts / 2)
            time.sleep(0.5)
    raise AssertionError("unreachable")  # pragma: no cover


class ZenohServer:
    """Queryables and stream subscriber over one Zenoh session, answering through ``engine``."""

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.prefix = settings.zenoh_prefix.rstrip("/")
        self._session: Any = None
        self._declared: list[Any] = []
        self._pool: ThreadPoolExecutor | None = None
        self._closing = False

    def start(self, session: Any = None) -> None:
        """Declare the queryables and the stream subscriber on ``session`` (this server closes
        it at :meth:`stop`), or on a session it opens (:func:`open_session`) when None."""
        self._session = session if session is not None else open_session(self.settings)
        self._pool = ThreadPoolExecutor(self.settings.zenoh_workers, thread_name_prefix="sqpd-zn")
        for operation in OPERATIONS:
            self._declared.append(
                self._session.declare_queryable(
                    f"{self.prefix}/{operation}", self._query_callback(operation)
                )
            )
        self._declared.append(
            self._session.declare_subscriber(f"{self.prefix}/scenes/*", self._on_sample)
        )
        s = self.settings
        where = s.zenoh_listen if s.zenoh_mode == "peer" else s.zenoh_connect
        log.info(
            "zenoh %s session on %s serving %s/*",
            s.zenoh_mode, ", ".join(where) or "scouted peers", self.prefix,
        )  # fmt: skip

    def stop(self) -> None:
        self._closing = True
        for entity in self._declared:
            try:
                entity.undeclare()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=False)
        if self._session is not None:
            self._session.close()
            self._session = None

    # -------------------------------------------------------------------- callbacks

    def _hand_off(self, fn: Any, *args: Any) -> None:
        pool = self._pool
        if pool is None or self._closing:
            return
        with contextlib.suppress(RuntimeError):  # the pool is shutting down
            pool.submit(fn, *args)

    def _query_callback(self, operation: str) -> Any:
        def callback(query: Any) -> None:
            # Only a hand-off here: no blocking work, no Zenoh calls in a callback.
            self._hand_off(self._serve_query, operation, query, time.perf_counter())

        return callback

    def _on_sample(self, sample: Any) -> None:
        self._hand_off(self._serve_sample, sample, time.perf_counter())

    # ---------------------------------------------------------------------- workers

    def _payload(self, carrier: Any) -> bytes:
        payload = carrier.payload
        return b"" if payload is None else bytes(payload.to_bytes())

    def _serve_query(self, operation: str, query: Any, start: float) -> None:
        """Parse and submit one query that arrived at ``start`` (the deadline counts from it)."""
        try:
            request = self.engine.parse(operation, self._payload(query), ENCODING)
            future = self.engine.submit(operation, request, since=start)
        except Exception as exc:
            self._reply(query, operation, start, exc)
            return
        future.add_done_callback(
            lambda f: self._hand_off(self._reply_future, query, operation, start, f)
        )

    def _reply_future(
        self, query: Any, operation: str, start: float, future: Future[WireModel]
    ) -> None:
        try:
            result: WireModel | BaseException = future.result(timeout=0)
        except BaseException as exc:
            result = exc
        self._reply(query, operation, start, result)

    def _reply(
        self, query: Any, operation: str, start: float, result: WireModel | BaseException
    ) -> None:
        status = 200
        try:
            if isinstance(result, BaseException):
                status, body = error_body(result)
                query.reply_err(codec.encode(body, ENCODING), encoding=ENCODING)
            else:
                query.reply(query.key_expr, codec.encode(result, ENCODING), encoding=ENCODING)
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
            self.engine.metrics.answered("zenoh", operation, status, time.perf_counter() - start)

    def _serve_sample(self, sample: Any, start: float) -> None:
        """Parse and submit one stream sample that arrived at ``start``."""
        key = str(sample.key_expr)
        robot = key.rsplit("/", 1)[-1]
        out_key = f"{self.prefix}/predictions/{robot}"
        try:
            request = self.engine.parse("predict", self._payload(sample), ENCODING)
            future = self.engine.submit("predict", request, since=start)
        except Exception as exc:
            self._publish(out_key, start, exc)
            return
        future.add_done_callback(lambda f: self._hand_off(self._publish_future, out_key, start, f))

    def _publish_future(self, key: str, start: float, future: Future[WireModel]) -> None:
        try:
            result: WireModel | BaseException = future.result(timeout=0)
        except BaseException as exc:
            result = exc
        self._publish(key, start, result)

    def _publish(self, key: str, start: float, result: WireModel | BaseException) -> None:
        status = 200
        if isinstance(result, BaseException):
            status, body = error_body(result)
            payload = codec.encode(body, ENCODING)
        else:
            payload = codec.encode(result, ENCODING)
        session = self._session
        try:
            if session is not None:
                session.put(key, payload, encoding=ENCODING)
        except Exception:
            status = 500
            log.warning("zenoh publish on %s failed", key, exc_info=True)
        self.engine.metrics.answered("zenoh-stream", "predict", status, time.perf_counter() - start)


__all__ = ["RequestError", "ZenohServer", "ZenohStartError", "open_session", "zenoh_config"]
