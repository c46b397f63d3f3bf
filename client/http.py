"""HTTP clients of the sqpd service: :class:`SqpdClient` (sync) and :class:`AsyncSqpdClient`.

Both speak msgpack by default (point clouds as binary float32 arrays; ``media="json"`` for
JSON), return the wire schema's typed answers, retry 503 ``queue_full`` / ``not_ready`` answers
and connection errors with exponential backoff and jitter (:class:`RetryPolicy`), and raise
:class:`SqpdError` carrying the service's error body for refused requests.

Units and frames: metres, radians, quaternions (x, y, z, w), the request's frame (normally the
robot base frame, z up; ``table_z`` is the table-top height in it)::

    with SqpdClient("http://127.0.0.1:8000") as client:
        answer = client.predict(point_cloud=cloud, push=((0.3, 0.0, 0.26), (1.0, 0.0, 0.0)))
        for obj in answer.objects:
            print(obj.shape.size, obj.pose_repulsed)
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, Literal, TypeVar

import httpx

from sqpd.client import codec
from sqpd.client._common import (
    RETRY_CODES,
    RetryPolicy,
    Sleep,
    SqpdError,
    parse_response,
    request_body,
    retry_wait,
)
from sqpd.client._operations import Objects, SyncOperations
from sqpd.client.plan_schema import PlanBudget, PlanRequest, PlanResponse, PlanTask
from sqpd.client.registry import Operation
from sqpd.client.schema import (
    ModelsResponse,
    PredictRequest,
    PredictResponse,
    RecognizeRequest,
    RecognizeResponse,
    RepulseRequest,
    RepulseResponse,
    RolloutRequest,
    RolloutResponse,
    SegmenterName,
    WireModel,
)

__all__ = ["RETRY_CODES", "AsyncSqpdClient", "RetryPolicy", "SqpdClient", "SqpdError"]

R = TypeVar("R", bound=WireModel)
Media = Literal["msgpack", "json"]
#: Connection-level errors worth retrying. A read timeout is not retried: the request arrived
#: and the service may still be computing; waiting again would multiply the timeout.
_RETRY_TRANSPORT = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.RemoteProtocolError,
    httpx.ReadError,
    httpx.WriteError,
    httpx.PoolTimeout,
)


def _media(media: Media) -> str:
    if media == "msgpack":
        return codec.MSGPACK
    if media == "json":
        return codec.JSON
    raise ValueError(f"media must be 'msgpack' or 'json', got {media!r}")


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


class _Base:
    def __init__(
        self,
        url: str,
        *,
        token: str | None,
        timeout: float,
        media: Media,
        retry: RetryPolicy | None,
        validate: bool,
    ) -> None:
        self.url = url.rstrip("/")
        self.media = _media(media)
        self.timeout = timeout
        self.retry = retry if retry is not None else RetryPolicy()
        self.validate = validate
        self.headers = {"accept": self.media, "content-type": self.media}
        if token is not None:
            self.headers["authorization"] = f"Bearer {token}"

    def _answer(self, response: httpx.Response, model: type[R], attempt: int) -> R:
        media = response.headers.get("content-type")
        if response.status_code == 200:
            return parse_response(model, response.content, media, attempt + 1)
        raise SqpdError.from_payload(response.status_code, response.content, media, attempt + 1)

    def _answer_or_wait(
        self, result: httpx.Response | httpx.HTTPError, model: type[R], attempt: int
    ) -> R | float:
        """What attempt ``attempt`` (0-based) came to: the typed answer, or the seconds to wait
        before the next attempt.

        Raises:
            SqpdError: the service's refusal, or the transport error (chained to the httpx
                exception), once the retry policy gives up.
        """
        if isinstance(result, httpx.HTTPError):
            error = self._transport_error(result, attempt)
            return retry_wait(self.retry, error, attempt, cause=result)
        try:
            return self._answer(result, model, attempt)
        except SqpdError as error:
            return retry_wait(self.retry, error, attempt, _retry_after(result))

    def _request(
        self, http: httpx.Client | httpx.AsyncClient, method: str, path: str, body: bytes | None
    ) -> httpx.Request:
        return http.build_request(
            method, self.url + path, content=body, headers=self.headers, timeout=self.timeout
        )

    def _body(self, operation: Operation, request: Any, fields: Mapping[str, Any]) -> bytes:
        return request_body(operation, request, fields, self.validate, self.media)

    @staticmethod
    def _transport_error(exc: httpx.HTTPError, attempt: int) -> SqpdError:
        if isinstance(exc, httpx.TimeoutException) and not isinstance(
            exc, httpx.ConnectTimeout | httpx.PoolTimeout
        ):
            return SqpdError(None, "timeout", f"no answer in time: {exc!r}", attempts=attempt + 1)
        code = "connection_error" if isinstance(exc, _RETRY_TRANSPORT) else "transport_error"
        return SqpdError(None, code, f"{type(exc).__name__}: {exc}", attempts=attempt + 1)


class SqpdClient(_Base, SyncOperations):
    """Synchronous HTTP client (``httpx.Client``); use it as a context manager or ``close()``.

    Args:
        url: the service's base URL, e.g. ``http://127.0.0.1:8000``.
        token: bearer token when the service has one.
        timeout: seconds per attempt (connect, read, write).
        media: ``"msgpack"`` (default, binary arrays) or ``"json"``.
        retry: the retry policy (default :class:`RetryPolicy`; ``RetryPolicy(attempts=1)`` for
            none).
        validate: validate requests here before sending (default); off, plain dicts go as
            they are and the service validates.
        sleep: how to wait between attempts (``time.sleep``; inject for tests).
        http: an ``httpx.Client`` to use (transport, proxies); the client's own otherwise.
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        *,
        token: str | None = None,
        timeout: float = 30.0,
        media: Media = "msgpack",
        retry: RetryPolicy | None = None,
        validate: bool = True,
        sleep: Sleep = time.sleep,
        http: httpx.Client | None = None,
    ) -> None:
        super().__init__(
            url, token=token, timeout=timeout, media=media, retry=retry, validate=validate
        )
        self.sleep = sleep
        self._own = http is None
        self.http = http if http is not None else httpx.Client(timeout=timeout)

    def close(self) -> None:
        if self._own:
            self.http.close()

    def __enter__(self) -> SqpdClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, method: str, path: str, body: bytes | None, model: type[R]) -> R:
        attempt = 0
        while True:
            result: httpx.Response | httpx.HTTPError
            try:
                result = self.http.send(self._request(self.http, method, path, body))
            except httpx.HTTPError as exc:
                result = exc
            outcome = self._answer_or_wait(result, model, attempt)
            if isinstance(outcome, WireModel):
                return outcome
            self.sleep(outcome)
            attempt += 1

    def _op(
        self, operation: Operation, request: Any, fields: Mapping[str, Any], model: type[R]
    ) -> R:
        return self._send("POST", f"/v1/{operation}", self._body(operation, request, fields), model)

    def models(self) -> ModelsResponse:
        """Every model of the service (``GET /v1/models``): name, version, metrics, shapes."""
        return self._send("GET", "/v1/models", None, ModelsResponse)


AsyncSleep = Callable[[float], Awaitable[None]]


class AsyncSqpdClient(_Base):
    """Asynchronous HTTP client (``httpx.AsyncClient``); the same methods as
    :class:`SqpdClient`, as coroutines. Use ``async with`` or ``await aclose()``.

    ``sleep`` is a coroutine function (``asyncio.sleep``; inject for tests).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        *,
        token: str | None = None,
        timeout: float = 30.0,
        media: Media = "msgpack",
        retry: RetryPolicy | None = None,
        validate: bool = True,
        sleep: AsyncSleep = asyncio.sleep,
        http: httpx.AsyncClient | None = None,
    ) -> None:
        super().__init__(
            url, token=token, timeout=timeout, media=media, retry=retry, validate=validate
        )
        self.sleep = sleep
        self._own = http is None
        self.http = http if http is not None else httpx.AsyncClient(timeout=timeout)

    async def aclose(self) -> None:
        if self._own:
            await self.http.aclose()

    async def __aenter__(self) -> AsyncSqpdClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def _send(self, method: str, path: str, body: bytes | None, model: type[R]) -> R:
        attempt = 0
        while True:
            result: httpx.Response | httpx.HTTPError
            try:
                result = await self.http.send(self._request(self.http, method, path, body))
            except httpx.HTTPError as exc:
                result = exc
            outcome = self._answer_or_wait(result, model, attempt)
            if isinstance(outcome, WireModel):
                return outcome
            await self.sleep(outcome)
            attempt += 1

    async def _op(
        self, operation: Operation, request: Any, fields: Mapping[str, Any], model: type[R]
    ) -> R:
        body = self._body(operation, request, fields)
        return await self._send("POST", f"/v1/{operation}", body, model)

    async def predict(
        self,
        request: PredictRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        push: Any = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
        tolerance: float | None = None,
        prior: Objects | None = None,
    ) -> PredictResponse:
        """See :meth:`SqpdClient.predict`."""
        fields = {"objects": objects, "point_cloud": point_cloud, "push": push,
                  "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation, "tolerance": tolerance,
                  "prior": prior}  # fmt: skip
        return await self._op("predict", request, fields, PredictResponse)

    async def repulse(
        self,
        request: RepulseRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        tolerance: float | None = None,
    ) -> RepulseResponse:
        """See :meth:`SqpdClient.repulse`."""
        return await self._op(
            "repulse", request, {"objects": objects, "tolerance": tolerance}, RepulseResponse
        )

    async def recognize(
        self,
        request: RecognizeRequest | Mapping[str, Any] | None = None,
        *,
        point_cloud: Any = None,
        table_z: float | None = None,
        segmentation: SegmenterName | None = None,
        prior: Objects | None = None,
    ) -> RecognizeResponse:
        """See :meth:`SqpdClient.recognize`."""
        fields = {"point_cloud": point_cloud, "table_z": table_z,
                  "segmentation": segmentation, "prior": prior}  # fmt: skip
        return await self._op("recognize", request, fields, RecognizeResponse)

    async def rollout(
        self,
        request: RolloutRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        pushes: Sequence[Any] | None = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
        tolerance: float | None = None,
        prior: Objects | None = None,
    ) -> RolloutResponse:
        """See :meth:`SqpdClient.rollout`."""
        fields = {"objects": objects, "point_cloud": point_cloud, "pushes": pushes,
                  "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation, "tolerance": tolerance,
                  "prior": prior}  # fmt: skip
        return await self._op("rollout", request, fields, RolloutResponse)

    async def plan(
        self,
        request: PlanRequest | Mapping[str, Any] | None = None,
        *,
        objects: Objects | None = None,
        point_cloud: Any = None,
        task: PlanTask | Mapping[str, Any] | None = None,
        budget: PlanBudget | Mapping[str, Any] | None = None,
        table_z: float | None = None,
        repulsion: bool | None = None,
        segmentation: SegmenterName | None = None,
    ) -> PlanResponse:
        """See :meth:`SqpdClient.plan`."""
        fields = {"objects": objects, "point_cloud": point_cloud, "task": task,
                  "budget": budget, "table_z": table_z, "repulsion": repulsion,
                  "segmentation": segmentation}  # fmt: skip
        return await self._op("plan", request, fields, PlanResponse)

    async def models(self) -> ModelsResponse:
        """See :meth:`SqpdClient.models`."""
        return await self._send("GET", "/v1/models", None, ModelsResponse)
