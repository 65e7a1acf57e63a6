"""The FastAPI application: ``create_app(settings)``.

Routes are in :mod:`service.routes`; this module wires the engine (the worker pool, or
the Ray Serve replicas: :mod:`service.engine`), the image store, the metrics, the body
limit and the one error shape
``{"error": {"code", "message", "field"}}`` for every failure.
"""

from __future__ import annotations

import asyncio
import logging
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException

from a2pm import __version__
from a2pm.errors import A2PMError

from .errors import ServiceError, error_body, from_library
from .engine import Engine
from .images import image_store
from .prepare_split import SeenImages
from .limits import Admission, BodyLimit
from .auth import KeyRing
from .maps import MapRegistry
from .metrics import Metrics
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger(__name__)

_HTTP_CODES = {400: "invalid_input", 401: "unauthorized", 404: "not_found",
               405: "method_not_allowed", 413: "payload_too_large", 415: "unsupported_media",
               422: "invalid_option"}


_IMAGE_FIELDS = ("image", "image0", "image1", "image0_id", "image1_id", "archive")


def _field_of(loc) -> str | None:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header", "form")]
    return ".".join(parts) or None


class _RequestMetrics:
    """ASGI middleware: requests by route template and status, latency by route."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = {"code": 500}

        async def sending(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)
        try:
            await self.app(scope, receive, sending)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or ("unmatched" if status["code"] == 404
                                                    else scope.get("path", ""))
            self.metrics.observe_request(path, status["code"], time.perf_counter() - t0)


#: the routes that run on a worker: admitted (or refused 503) before their body is read
WORKER_ROUTES = ("/v1/match", "/match", "/v1/images", "/v1/localize")

#: room for the multipart framing around a map archive of max_map_bytes (choice: a form's
#: boundaries and headers are well under 1 KiB; the archive itself is checked to the byte)
MAP_FORM_SLACK = 64 * 1024


def _limits_text() -> str:
    """The limits a client can hit, with their defaults (fixed text: openapi.json must not
    depend on the environment it is generated in; GET /v1/info has the running values)."""
    d = {name: f.default for name, f in Settings.model_fields.items()}
    return (f"Limits (defaults; GET /v1/info answers the running service's): a request body of at "
            f"most {d['max_body_bytes']} bytes and an image of at most {d['max_pixels']} pixels "
            f"(413, the pixel count read from the file header before decoding); the options field "
            f"at most {d['max_options_bytes']} bytes and {d['max_options_depth']} levels of nesting "
            f"(422, field 'options'); options.size at most {d['max_size']} and options.max_keypoints at "
            f"most {d['max_keypoints']} (422); a form of at most {d['max_form_files']} files and "
            f"{d['max_form_fields']} other fields (400); the workers (default: one per core) plus a "
            f"queue of {d['queue_size']} requests: past that 503 at once with Retry-After "
            f"{d['retry_after_s']} s, before the body is read; a deadline of {d['deadline_s']:g} s "
            f"per request, queue wait included (504; options.timeout_s may shorten it). Any "
            f"image of at least 1x1 pixel is matched (possibly with no matches). A map archive "
            f"(POST /v1/maps) of at most {d['max_map_bytes']} bytes (413, max_map_bytes), "
            f"unpacking to at most 4 times that.")


def create_app(settings: Settings | None = None, start_pool: bool = True,
               engine: Engine | None = None) -> FastAPI:
    """The app; ``start_pool=False`` builds it without workers (OpenAPI generation).

    ``engine``: what runs the jobs (default: the embedded :class:`service.pool.WorkerPool`;
    the Ray Serve ingress passes a :class:`service.ray.engine.RayEngine`)."""
    settings = settings or Settings()
    if engine is None:
        from .pool import WorkerPool
        engine = WorkerPool(settings)
    metrics = Metrics(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.decode_slots = asyncio.Semaphore(settings.decode_threads)
        if start_pool:
            await asyncio.get_running_loop().run_in_executor(None, app.state.maps.start)
            engine.start()
        try:
            yield
        finally:
            if start_pool:
                await engine.shutdown()

    app = FastAPI(
        title="a2pm",
        version=__version__,
        description=("Area-to-point image matching (MESA / DMESA) as a service: POST an image pair, "
                     "get area boxes, point matches and the relative pose; upload a map "
                     "(POST /v1/maps) and localize a query image in it (POST /v1/localize). Coordinates are pixels of "
                     "the images as sent (EXIF orientation applied), x right, y down, the centre of "
                     "the top-left pixel at (0, 0). Every error body is "
                     '{"error": {"code", "message", "field"}}. ' + _limits_text()),
        lifespan=lifespan,
        # text fields are bounded by max_options_bytes (a 422 naming the field), not here
        form_limits={"max_files": settings.max_form_files, "max_fields": settings.max_form_fields,
                     "max_part_size": settings.max_body_bytes},
    )
    app.state.settings = settings
    app.state.keys = KeyRing(settings.api_key, settings.api_keys_file)  # a bad file: no start
    app.state.engine = engine
    app.state.metrics = metrics
    app.state.seen = SeenImages()
    app.state.images = image_store(settings, on_error=lambda: metrics.store_error("images"))
    app.state.maps = MapRegistry(settings.resolved_maps_dir(), settings.max_map_bytes,
                                 grace_s=settings.deadline_s,
                                 keep_versions=settings.map_versions,
                                 max_ratio=settings.map_max_ratio,
                                 min_free_bytes=settings.map_min_free_bytes)
    metrics.watch_maps(lambda: len(app.state.maps.list()))

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        return JSONResponse(error_body(exc.code, exc.message, exc.field, exc.reason),
                            status_code=exc.status, headers=exc.headers)

    @app.exception_handler(A2PMError)
    async def _library_error(request: Request, exc: A2PMError):
        err = from_library(exc)
        return JSONResponse(error_body(err.code, err.message, err.field, err.reason),
                            status_code=err.status)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        field = _field_of(first.get("loc", ()))
        msg = f"{field}: {first.get('msg')}" if field else str(first.get("msg"))
        if field and field.split(".")[0] in _IMAGE_FIELDS:  # a missing or non-file image
            return JSONResponse(error_body("invalid_input", msg, field), status_code=400)
        return JSONResponse(error_body("invalid_option", msg, field), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if isinstance(exc.__cause__, ServiceError):  # e.g. the body limit hit while parsing a form
            return await _service_error(request, exc.__cause__)
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        detail = str(exc.detail)
        if isinstance(exc.__cause__, MultiPartException):  # too many files or fields, a bad form
            detail = f"the multipart form cannot be read: {exc.__cause__.message}"
        return JSONResponse(error_body(code, detail), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unexpected error")
        return JSONResponse(error_body("internal_error", f"{type(exc).__name__}: {exc}"),
                            status_code=500)

    def openapi() -> dict:
        """FastAPI's document, plus the schema of the JSON in the options form field."""
        if app.openapi_schema is None:
            from .schemas import LocalizeOptions, MatchOptions
            doc = FastAPI.openapi(app)
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            for model in (MatchOptions, LocalizeOptions):
                schemas[model.__name__] = model.model_json_schema(
                    ref_template="#/components/schemas/{model}")
        return app.openapi_schema

    app.openapi = openapi

    from .map_routes import router as map_router
    from .page import router as page_router
    from .routes import router
    app.include_router(router)
    app.include_router(map_router)
    app.include_router(page_router)  # the viewer page (/, /ui): no key, not in the schema
    app.add_middleware(Admission, engine=engine, paths=WORKER_ROUTES)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, paths={
        "/v1/maps": (settings.max_map_bytes + MAP_FORM_SLACK, "max_map_bytes")})
    app.add_middleware(_RequestMetrics, metrics=metrics)
    return app
