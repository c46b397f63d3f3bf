"""What the HTTP and Zenoh clients share: the error type, the retry policy, request building and
answer parsing. No torch, no transport.

Units and frames: metres, radians, quaternions (x, y, z, w), the request's frame (normally the
robot base frame, z up).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from pydantic import ValidationError

from sqpd.client import codec
from sqpd.client.registry import REQUEST_MODELS, Operation
from sqpd.client.schema import (
    ErrorBody,
    ErrorDetail,
    PointCloud,
    Push,
    WireModel,
    error_details,
)

W = TypeVar("W", bound=WireModel)

#: Error codes worth retrying: the service is overloaded or still warming up. A 503
#: ``model_not_loaded`` is not retried (the model will not appear by waiting).
RETRY_CODES: frozenset[str] = frozenset(
    {"queue_full", "overloaded", "not_ready", "connection_error"}
)


class SqpdError(Exception):
    """A request the service refused, or one that got no answer.

    Attributes:
        status: the HTTP status of the answer (also on Zenoh error replies); None when no answer
            arrived (connection error, timeout) or the client refused the request itself.
        code: the service's error code (``validation_error``, ``queue_full``, ...), or one of the
            client's own: ``connection_error``, ``timeout``, ``client_validation_error``,
            ``bad_response``.
        message: in words.
        details: the fields and rules broken (:class:`~sqpd.client.schema.ErrorDetail`).
        model: the missing model for ``model_not_loaded``.
        body: the service's :class:`~sqpd.client.schema.ErrorBody` when it sent one.
        attempts: how many attempts were made.
    """

    def __init__(
        self,
        status: int | None,
        code: str,
        message: str,
        details: Sequence[ErrorDetail] = (),
        model: str | None = None,
        body: ErrorBody | None = None,
        attempts: int = 1,
    ) -> None:
        self.status = status
        self.code = code
        self.message = message
        self.details = list(details)
        self.model = model
        self.body = body
        self.attempts = attempts
        super().__init__(str(self))

    def __str__(self) -> str:
        head = f"{self.status} {self.code}" if self.status is not None else self.code
        text = f"{head}: {self.message}"
        if self.details:
            text += "; " + "; ".join(f"{d.field}: {d.message} [{d.rule}]" for d in self.details)
        return text

    @property
    def fields(self) -> list[str]:
        """The dotted paths of the offending fields."""
        return [d.field for d in self.details]

    @property
    def retryable(self) -> bool:
        """Whether waiting and retrying may help (503 queue_full / not_ready, no connection)."""
        return self.code in RETRY_CODES

    @classmethod
    def from_body(cls, body: ErrorBody, attempts: int = 1) -> SqpdError:
        info = body.error
        return cls(info.status, info.code, info.message, info.details, info.model, body, attempts)

    @classmethod
    def from_payload(
        cls, status: int | None, payload: bytes, media: str | None, attempts: int = 1
    ) -> SqpdError:
        """From an error answer's bytes: the service's ErrorBody when it is one, else a
        ``bad_response`` error quoting the start of the payload."""
        try:
            body = ErrorBody.model_validate(codec.decode(payload, media or codec.JSON))
        except (codec.CodecError, ValidationError):
            snippet = payload[:200].decode("utf-8", "replace")
            return cls(status, "bad_response", f"unexpected error answer: {snippet!r}",
                       attempts=attempts)  # fmt: skip
        return cls.from_body(body, attempts)


@dataclass
class RetryPolicy:
    """Bounded retries with exponential backoff and jitter.

    Attempt ``k`` (0-based) that fails with a retryable error waits
    ``min(max_delay, base_delay * multiplier**k) * U(1 - jitter, 1)`` seconds (at least the
    service's ``Retry-After`` when ``respect_retry_after`` and the answer has one, capped at
    ``max_delay``), then tries again, at most ``attempts`` times in all.

    Attributes:
        attempts: total attempts (1 = no retry).
        base_delay, max_delay: seconds.
        multiplier: growth per attempt.
        jitter: fraction of the delay drawn at random (0 = none, 1 = full jitter).
        seed: seeds the jitter (None: random).
        codes: error codes retried (default :data:`RETRY_CODES`).
        respect_retry_after: honour a ``Retry-After`` header (HTTP only).
    """

    attempts: int = 4
    base_delay: float = 0.1
    max_delay: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.5
    seed: int | None = None
    codes: frozenset[str] = RETRY_CODES
    respect_retry_after: bool = True
    _rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError("attempts must be at least 1")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter must be in [0, 1]")
        self._rng = random.Random(self.seed)

    def should_retry(self, error: SqpdError, attempt: int) -> bool:
        """Whether attempt ``attempt`` (0-based), which failed with ``error``, is retried."""
        return attempt + 1 < self.attempts and error.code in self.codes

    def delay(self, attempt: int, retry_after: float | None = None) -> float:
        """Seconds to wait after failed attempt ``attempt`` (0-based)."""
        base = min(self.max_delay, self.base_delay * self.multiplier**attempt)
        wait = base * (1.0 - self.jitter * self._rng.random())
        if self.respect_retry_after and retry_after is not None and retry_after > 0:
            wait = max(wait, min(retry_after, self.max_delay))
        return wait


NO_RETRY = RetryPolicy(attempts=1)


def retry_wait(
    policy: RetryPolicy,
    error: SqpdError,
    attempt: int,
    retry_after: float | None = None,
    cause: BaseException | None = None,
) -> float:
    """Retry or raise: the seconds to wait before retrying attempt ``attempt`` (0-based), which
    failed with ``error`` (``retry_after``: the service's ``Retry-After``, seconds).

    Raises:
        SqpdError: ``error`` itself (chained to ``cause`` when given) when ``policy`` gives up.
    """
    if not policy.should_retry(error, attempt):
        if cause is None:
            raise error
        raise error from cause
    return policy.delay(attempt, retry_after)


# ------------------------------------------------------------------------- request building


def _point_cloud(value: Any) -> Any:
    if value is None or isinstance(value, PointCloud | Mapping):
        return value
    return {"points": np.asarray(value, dtype=np.float32)}


def _push(value: Any) -> Any:
    if value is None or isinstance(value, Push | Mapping):
        return value
    start, direction = value
    return {"start": start, "direction": direction}


def build_request(
    operation: Operation,
    request: WireModel | Mapping[str, Any] | None,
    fields: Mapping[str, Any],
    validate: bool,
) -> WireModel | dict[str, Any]:
    """The request of ``operation``: ``request`` itself, or a request built from the keyword
    ``fields`` (None values dropped). ``point_cloud`` may be an (N, 3) array (metres), ``push``
    a ``(start, direction)`` pair, ``pushes`` a list of pushes in any of these forms.

    With ``validate`` the result is the operation's request model (checked here, before
    sending); without it a plain dict is sent as is and the service validates.

    Raises:
        SqpdError: ``client_validation_error`` (status None) naming the fields.
        TypeError: for both ``request`` and keyword fields.
    """
    model = REQUEST_MODELS[operation]
    given = {k: v for k, v in fields.items() if v is not None}
    if request is not None:
        if given:
            raise TypeError(f"pass either a request or keyword fields, not both: {sorted(given)}")
        if isinstance(request, model):
            return request
        if isinstance(request, WireModel):
            raise TypeError(f"{operation} takes a {model.__name__}, got {type(request).__name__}")
        data: dict[str, Any] = dict(request)
    else:
        data = given
        if "point_cloud" in data:
            data["point_cloud"] = _point_cloud(data["point_cloud"])
        if "push" in data:
            data["push"] = _push(data["push"])
        if "pushes" in data:
            data["pushes"] = [_push(p) for p in data["pushes"]]
    if not validate:
        return data
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        details = error_details(
            exc.errors(include_url=False, include_context=False, include_input=False)
        )
        raise SqpdError(
            None, "client_validation_error",
            f"invalid {model.__name__} (not sent)", details,
        ) from None  # fmt: skip


def encode_request(request: WireModel | Mapping[str, Any], media: str) -> bytes:
    """Bytes of ``request`` in ``media`` (msgpack carries point clouds as binary arrays)."""
    try:
        return codec.encode(request, media)
    except codec.CodecError as exc:
        raise SqpdError(None, "client_validation_error", f"cannot encode: {exc}") from None


def request_body(
    operation: Operation,
    request: WireModel | Mapping[str, Any] | None,
    fields: Mapping[str, Any],
    validate: bool,
    media: str,
) -> bytes:
    """The bytes to send for ``operation``: :func:`build_request`, then :func:`encode_request`."""
    return encode_request(build_request(operation, request, fields, validate), media)


def parse_response(model: type[W], payload: bytes, media: str | None, attempts: int = 1) -> W:
    """The typed answer from its bytes.

    Raises:
        SqpdError: ``bad_response`` when the bytes are not a valid ``model``.
    """
    try:
        return model.model_validate(codec.decode(payload, media or codec.JSON))
    except (codec.CodecError, ValidationError) as exc:
        raise SqpdError(None, "bad_response", f"cannot read the {model.__name__}: {exc}",
                        attempts=attempts) from None  # fmt: skip


Sleep = Callable[[float], None]
