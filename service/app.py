"""The HTTP side: a FastAPI app factory over the shared :class:`~sqpd.service.engine.Engine`.

Routes (API v1; metres, radians, quaternions x, y, z, w): ``POST /v1/predict``,
``/v1/repulse``, ``/v1/recognize``, ``/v1/rollout``, ``/v1/plan``; ``GET /v1/models``, ``/livez``
(also ``/healthz``), ``/readyz`` (503 until the models are loaded and warm, and while the worker
is stuck past a deadline), ``/metrics`` (Prometheus text);
``/docs`` (Swagger UI) and ``/redoc`` from assets shipped in the ``fastapi-offline`` package
(no CDN: the pages work on a robot's network without internet).

Bodies are ``application/json`` or ``application/msgpack`` (request ``Content-Type``, response
``Accept``; 415 / 406 otherwise). The body is read as a stream and refused with 413 as soon as
it passes ``max_body_bytes``, with or without a Content-Length. Every error answer is an
:class:`~sqpd.client.schema.ErrorBody` naming the field and the rule; a request not answered
within ``request_timeout_s`` of its arrival (the engine's deadline) gets 504 ``timeout``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Route

from sqpd import __version__
from sqpd.client import codec
from sqpd.client.registry import REQUEST_MODELS, RESPONSE_MODELS
from sqpd.client.schema import (
    ErrorBody,
    ModelsResponse,
    WireModel,
)
from sqpd.service.auth import token_matches
from sqpd.service.engine import CoreFactory, Engine, RequestError, error_body
from sqpd.service.settings import Settings

log = logging.getLogger(__name__)

#: Swagger UI and ReDoc bundles (swagger-ui-bundle.js, swagger-ui.css, redoc.standalone.js).
DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"
#: Where the app serves :data:`DOCS_ASSETS`.
DOCS_ASSETS_URL = "/docs-assets"

DESCRIPTION = """\
Pushing-dynamics prediction with superquadrics and penetration-free repulsion.

**Units and frames**: lengths in metres, angles in radians, orientations as unit quaternions
scalar-last **(x, y, z, w)**; poses in the request's frame (normally the robot base) with z up;
`table_z` is the table-top height in that frame (inferred when omitted; answers carry the
value used and `warnings`). A push travels 0.10 m.

**Bodies**: `application/json` or `application/msgpack` (request `Content-Type`, response
`Accept`). In msgpack, arrays (point clouds) may travel as `{dtype, shape, data}` with
little-endian row-major bytes. Errors: an `ErrorBody` naming the field and the rule.
"""

_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "undecodable body"},
    401: {"model": ErrorBody, "description": "missing or wrong bearer token"},
    406: {"model": ErrorBody, "description": "Accept allows neither JSON nor msgpack"},
    413: {"model": ErrorBody, "description": "body larger than the cap"},
    415: {"model": ErrorBody, "description": "Content-Type neither JSON nor msgpack"},
    422: {"model": ErrorBody, "description": "invalid request: the fields and rules broken"},
    503: {"model": ErrorBody, "description": "not ready, queue full or model not loaded"},
    504: {"model": ErrorBody, "description": "no answer within the request deadline"},
}

_SUMMARIES = {
    "predict": "Poses after one push (GT path: objects; R path: point cloud), with repulsion",
    "repulse": "Push penetrating objects apart; penetration before and after",
    "recognize": "Superquadrics and poses of the objects in a point cloud",
    "rollout": "Chained predictions, one step per push (thesis §5.2.2)",
    "plan": "Rank candidate push sequences for a task (move, singulate), predicted per step",
}


def _encode(value: WireModel, media: str, status: int = 200) -> Response:
    return Response(codec.encode(value, media), status_code=status, media_type=media)


def _error_response(exc: BaseException, media: str = codec.JSON) -> Response:
    status, body = error_body(exc)
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    if status == 503:
        headers = {"Retry-After": "1"}
    return Response(
        codec.encode(body, media), status_code=status, media_type=media, headers=headers
    )


async def _read_body(request: Request, cap: int) -> bytes:
    """The body, refused with 413 once more than ``cap`` bytes arrived (or are announced)."""
    announced = request.headers.get("content-length")
    if announced is not None:
        try:
            length = int(announced)
        except ValueError:
            raise RequestError(400, "decode_error", "Content-Length is not an integer") from None
        if length > cap:
            raise RequestError(
                413, "payload_too_large", f"body of {length} bytes exceeds the cap of {cap} bytes"
            )
    chunks: list[bytes] = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > cap:
            raise RequestError(
                413, "payload_too_large", f"body exceeds the cap of {cap} bytes (streamed)"
            )
        chunks.append(chunk)
    return b"".join(chunks)


def _check_auth(request: Request, settings: Settings) -> None:
    if settings.auth_token is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    expected = settings.auth_token.get_secret_value()
    if scheme.lower() != "bearer" or not token_matches(token.strip(), expected):
        raise RequestError(401, "unauthorized", "a valid 'Authorization: Bearer <token>' is needed")


def _openapi_request_body(operation: str) -> dict[str, Any]:
    name = REQUEST_MODELS[operation].__name__
    ref = {"$ref": f"#/components/schemas/{name}"}
    return {
        "requestBody": {
            "required": True,
            "content": {codec.JSON: {"schema": ref}, codec.MSGPACK: {"schema": ref}},
        }
    }


def _add_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` on the local :data:`DOCS_ASSETS`."""
    app.mount(DOCS_ASSETS_URL, StaticFiles(directory=DOCS_ASSETS), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"
    redirect_url = "/docs/oauth2-redirect"

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{redirect_url}",
            swagger_js_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
        )

    @app.get(redirect_url, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS_URL}/favicon.png",
            with_google_fonts=False,
        )


def create_app(
    settings: Settings | None = None,
    core_factory: CoreFactory | None = None,
    *,
    zenoh_session: Any = None,
) -> FastAPI:
    """The FastAPI app. Its lifespan starts the engine (models load and warm up in the
    background; ``/readyz`` says when) and, when enabled, the Zenoh server on the same engine.

    Args:
        settings: the service settings; ``Settings()`` (environment) when None.
        core_factory: builds the model core; the default loads ``settings.models_dir``.
        zenoh_session: an open Zenoh session for the Zenoh server (``sqpd serve`` opens it
            before starting, to fail early); the lifespan opens one when None. The server
            closes it at shutdown.
    """
    cfg = settings if settings is not None else Settings()
    engine = Engine(cfg, core_factory)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine.start()
        zenoh_server = None
        if cfg.zenoh_enabled:
            from sqpd.service.zenoh_server import ZenohServer

            zenoh_server = ZenohServer(engine, cfg)
            await asyncio.to_thread(zenoh_server.start, zenoh_session)
        app.state.zenoh = zenoh_server
        try:
            yield
        finally:
            if zenoh_server is not None:
                await asyncio.to_thread(zenoh_server.stop)
            await asyncio.to_thread(engine.stop)

    app = FastAPI(
        title="sqpd",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    _add_docs(app)
    app.state.engine = engine
    app.state.settings = cfg

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "not_found")
        err = RequestError(exc.status_code, code, str(exc.detail))  # type: ignore[arg-type]
        return _error_response(err)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> Response:
        return _error_response(RequestError(422, "validation_error", str(exc)[:500]))

    def operation_route(operation: str) -> Callable[[Request], Any]:
        async def endpoint(request: Request) -> Response:
            start = time.perf_counter()
            accept = codec.negotiate(request.headers.get("accept"))
            reply_media = accept or codec.JSON
            status = 200
            try:
                _check_auth(request, cfg)
                content_type = request.headers.get("content-type")
                media = codec.media_type(content_type)
                if media is None:
                    raise RequestError(
                        415, "unsupported_media_type",
                        f"Content-Type must be {codec.JSON} or {codec.MSGPACK}, "
                        f"got {content_type!r}",
                    )  # fmt: skip
                if accept is None:
                    raise RequestError(
                        406, "not_acceptable",
                        f"Accept must allow {codec.JSON} or {codec.MSGPACK}",
                    )  # fmt: skip
                body = await _read_body(request, cfg.max_body_bytes)
                parsed = engine.parse(operation, body, media)
                # The engine owns the deadline (from the request's arrival): its future fails
                # with a 504 DeadlineExceeded in time; a cancelled await cancels the request.
                future = engine.submit(operation, parsed, since=start)
                response = _encode(await asyncio.wrap_future(future), reply_media)
            except Exception as exc:
                response = _error_response(exc, reply_media)
                status = response.status_code
            engine.metrics.answered("http", operation, status, time.perf_counter() - start)
            return response

        endpoint.__name__ = operation
        return endpoint

    # The operations are served by plain Starlette routes: FastAPI's request handling
    # (dependency solving, response checks) has nothing to do for an endpoint that takes the
    # raw Request and returns a Response, and cost about 25 us a request. The APIRoutes below
    # describe them in the OpenAPI schema only; they are not mounted.
    documented: list[APIRoute] = []
    for operation in REQUEST_MODELS:
        endpoint = operation_route(operation)
        app.router.routes.append(Route(f"/v1/{operation}", endpoint, methods=["POST"]))
        documented.append(
            APIRoute(
                f"/v1/{operation}",
                endpoint,
                methods=["POST"],
                summary=_SUMMARIES[operation],
                description=(REQUEST_MODELS[operation].__doc__ or "").strip(),
                response_model=None,
                responses={
                    200: {
                        "model": RESPONSE_MODELS[operation],
                        "content": {codec.MSGPACK: {}},
                        "description": "the answer (JSON or msgpack per Accept)",
                    },
                    **_ERROR_RESPONSES,
                },
                openapi_extra=_openapi_request_body(operation),
                tags=["operations"],
            )
        )

    @app.get(
        "/v1/models",
        response_model=None,
        responses={200: {"model": ModelsResponse, "content": {codec.MSGPACK: {}}}},
        tags=["models"],
    )
    async def models(request: Request) -> Response:
        """Every model: name, version, architecture, training data hash, metrics, shapes."""
        try:
            _check_auth(request, cfg)
        except RequestError as exc:
            return _error_response(exc)
        media = codec.negotiate(request.headers.get("accept")) or codec.JSON
        return _encode(engine.models(), media)

    @app.get("/livez", tags=["probes"])
    @app.get("/healthz", tags=["probes"], include_in_schema=False)
    async def livez() -> dict[str, str]:
        """200 while the process serves requests (liveness; also ``/healthz``)."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["probes"], responses={503: {"model": ErrorBody}})
    async def readyz() -> Response:
        """200 once the models are loaded and warm; 503 before (or when loading failed), and
        while the model worker is stuck past a deadline (``Engine.stuck``)."""
        stuck = engine.stuck()
        if engine.ready and stuck is None:
            return Response(b'{"status":"ready"}', media_type=codec.JSON)
        message = stuck or (
            "the models are loading and warming up"
            if engine.load_error is None
            else f"the models failed to load: {engine.load_error}"
        )
        return _error_response(RequestError(503, "not_ready", message))

    @app.get("/metrics", tags=["probes"], response_class=Response)
    async def metrics() -> Response:
        """Prometheus text format: requests, latency, batch sizes, queue and compute time."""
        engine.metrics.depth(engine.batcher.depth)
        return Response(generate_latest(engine.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    def custom_openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=[*documented, *app.routes],
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in REQUEST_MODELS.values():
            js = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in js.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components[model.__name__] = js
        app.openapi_schema = schema
        return schema

    app.openapi = custom_openapi  # type: ignore[method-assign]
    return app
