"""The HTTP routes: ``/v1/match`` (also ``/match``, the same handler), ``/v1/images``,
``/v1/maps`` (and ``/v1/maps/{id}``), ``/v1/localize``, ``/v1/info``, ``/livez``,
``/readyz``, ``/metrics``.

Images come as multipart file fields (``image0``, ``image1``; ``image`` for an
upload) or, in ``/v1/match``, as the id an upload returned (``image0_id``,
``image1_id``): for each side exactly one of the two.  ``options`` is a JSON object
in a form field (:class:`service.schemas.MatchOptions`).
"""

from __future__ import annotations

import json
import math
import re
import time

import numpy as np
from fastapi import APIRouter, Depends, File, Form, Request, Security, UploadFile
from fastapi.responses import JSONResponse, Response
from fastapi.security import APIKeyHeader
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from .errors import (Forbidden, InvalidInput, InvalidOption, NotFound, NotReady, Unauthorized,
                     error_body)
from .images import decode_upload, image_id
from .prepare_split import SeenImages, job_record, run_match
from .metrics import CONTENT_TYPE_LATEST
from .schemas import (MATCH_AREAS, COORDINATES, MATCHERS, ErrorResponse, HealthResponse, ImageResponse,
                      InfoResponse, MatchOptions, MatchResponse)

__all__ = ["router"]

router = APIRouter()
_key_header = APIKeyHeader(name="X-API-Key", auto_error=False,
                           description="needed when the service runs with keys "
                                       "(A2PM_API_KEYS_FILE or A2PM_API_KEY); the route's "
                                       "scope is its x-a2pm-scope (match or admin)")

#: the options field holds JSON: its schema is MatchOptions (added to the document by the app)
OPTIONS_SCHEMA_EXTRA = {"contentMediaType": "application/json",
                        "contentSchema": {"$ref": "#/components/schemas/MatchOptions"}}

_ERRORS = {code: {"model": ErrorResponse, "description": what} for code, what in (
    (400, "bad input: an empty or missing image, a malformed form"),
    (401, "missing or wrong X-API-Key"),
    (403, "the key lacks the route's scope (x-a2pm-scope)"),
    (404, "unknown image id (or map id)"),
    (413, "body or image too large"),
    (415, "the bytes are not an image the decoder reads"),
    (422, "unknown or malformed option (the field and the allowed values are named)"),
    (502, "the worker running the request died (it is replaced)"),
    (503, "overloaded (Retry-After) or not ready"),
    (504, "deadline exceeded"),
)}


def require(scope: str):
    """The dependency that lets a request through when its X-API-Key has ``scope``
    (:mod:`service.auth`): 401 without a known key, 403 with one of another scope."""
    def check(request: Request, key: str | None = Security(_key_header)) -> None:
        ring = request.app.state.keys
        if not ring.enabled:
            return
        scopes = ring.scopes_of(key)
        if scopes is None:
            raise Unauthorized("missing or wrong API key: send it in the X-API-Key header",
                               field="X-API-Key")
        if scope not in scopes:
            raise Forbidden(f"this key's scope is {', '.join(sorted(scopes))}; this route "
                            f"needs {scope}", field="X-API-Key")
    return check


def scoped(scope: str, openapi_extra: dict | None = None) -> dict:
    """A route's keyword arguments for its scope: the check and the schema's x-a2pm-scope
    (beside the route's own ``openapi_extra``)."""
    return {"dependencies": [Depends(require(scope))],
            "openapi_extra": {**(openapi_extra or {}), "x-a2pm-scope": scope}}


def _finite(x):
    """JSON-safe: a non-finite float becomes null (in lists and dicts too)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"?')
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")


def json_depth(text: str) -> int:
    """How deep the arrays and objects of a JSON text nest, found without parsing it
    (brackets inside strings do not count; malformed text gets some depth, never an error)."""
    brackets = _NOT_BRACKET.sub("", _STRING.sub("", text))
    depth = deepest = 0
    for ch in brackets:
        depth += 1 if ch in "[{" else -1
        deepest = max(deepest, depth)
    return deepest


def _parse_options(text: str | None, settings, model=MatchOptions):
    if text is None or not text.strip():
        return model()
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > settings.max_options_bytes:
        raise InvalidOption(f"options is {size} bytes, more than the limit of "
                            f"{settings.max_options_bytes} bytes", field="options")
    depth = json_depth(text)
    if depth > settings.max_options_depth:
        raise InvalidOption(f"options nests {depth} levels deep, more than the limit of "
                            f"{settings.max_options_depth}", field="options")
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, an over-long integer
        raise InvalidOption(f"options must be a JSON object: {exc}", field="options") from None
    if not isinstance(raw, dict):
        raise InvalidOption(f"options must be a JSON object, got {type(raw).__name__}",
                            field="options")
    try:
        opts = model.model_validate(raw)
    except ValidationError as exc:
        e = exc.errors()[0]
        name = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            raise InvalidOption(f"unknown option '{name}'; allowed: "
                                f"{', '.join(model.model_fields)}",
                                field=f"options.{name}") from None
        msg = e["msg"].removeprefix("Value error, ")
        raise InvalidOption(f"options.{name}: {msg}", field=f"options.{name}") from None
    for name, limit in (("size", settings.max_size), ("max_keypoints", settings.max_keypoints)):
        value = getattr(opts, name, None)
        if value is not None and value > limit:
            raise InvalidOption(f"options.{name}: {value} is more than this service's limit of "
                                f"{limit} (max_{name.removeprefix('max_')} in GET /v1/info)",
                                field=f"options.{name}")
    return opts


async def _read(upload: UploadFile, field: str, request: Request) -> np.ndarray:
    data = await upload.read()
    async with request.app.state.decode_slots:
        return await run_in_threadpool(decode_upload, data, field,
                                       request.app.state.settings.max_pixels)


async def _image(request: Request, upload: UploadFile | None, image_id: str | None,
                 side: str) -> tuple[np.ndarray, str | None]:
    if upload is not None and image_id:
        raise InvalidInput(f"give either {side} or {side}_id, not both", field=side)
    if upload is not None:
        return await _read(upload, side, request), None
    if image_id:
        image = await run_in_threadpool(request.app.state.images.get, image_id)
        if image is None:
            raise NotFound(f"{side}_id: no uploaded image has the id {image_id!r} (upload it with "
                           "POST /v1/images; the store keeps the most recently used ones)",
                           field=f"{side}_id")
        return image, image_id
    raise InvalidInput(f"{side} is missing: send the file as {side}, or the id of an uploaded "
                       f"image as {side}_id", field=side)


def _pair_hits(hits: dict, jobs: list) -> dict:
    """The answer's ``cache_hits``, per image (``features0``, ``segmentation1``, ...): the
    match job's, except where a per-image prepare job ran first, whose hits say whether the
    image's products were cached before this request (the match job then found them)."""
    out = dict(hits)
    for job in jobs:
        if job["job"] in ("prepare0", "prepare1"):
            for product, hit in job["cache_hits"].items():
                out[product + job["job"][-1]] = hit
    return out


def _meta(image: np.ndarray, key: str | None) -> dict:
    from .images import image_id
    return {"id": key or image_id(image), "width": int(image.shape[1]), "height": int(image.shape[0]),
            "channels": 1 if image.ndim == 2 else 3}


def _admitted(request: Request) -> bool:
    """Whether :class:`service.limits.Admission` gave this request its place already."""
    return bool(getattr(request.state, "admitted", False))


def _deadline(request: Request, timeout_s: float | None = None) -> float:
    limit = request.app.state.settings.deadline_s
    return request.state.t0 + (min(limit, timeout_s) if timeout_s else limit)


@router.post("/v1/match", response_model=MatchResponse, responses=_ERRORS,
             **scoped("match"), summary="Match an image pair")
@router.post("/match", response_model=MatchResponse, responses=_ERRORS,
             **scoped("match"), summary="Match an image pair (alias of /v1/match)",
             description="The same handler as POST /v1/match, kept for the clients that were "
                         "promised this path; POST /v1/match is the documented one.")
async def match(request: Request,
                image0: UploadFile | None = File(None, description="image 0 (JPEG, PNG, WebP, TIFF, "
                                                 "BMP, PNM; gray or colour; EXIF orientation applied)"),
                image1: UploadFile | None = File(None, description="image 1"),
                image0_id: str | None = Form(None, description="instead of image0: an id from "
                                             "POST /v1/images"),
                image1_id: str | None = Form(None, description="instead of image1: an id"),
                options: str | None = Form(None, description="a JSON object: "
                                           + ", ".join(MatchOptions.model_fields)
                                           + " (schema MatchOptions); at most max_options_bytes "
                                           "and max_options_depth levels deep (GET /v1/info)",
                                           json_schema_extra=OPTIONS_SCHEMA_EXTRA)):
    """Areas, point matches and the relative pose of one image pair; coordinates in """ \
        """pixels of the images as sent."""
    request.state.t0 = t0 = time.monotonic()
    settings = request.app.state.settings
    opts = _parse_options(options, settings)
    kwargs = opts.for_worker({"area": settings.area, "matcher": settings.matcher,
                              "size": settings.size, "estimator": settings.estimator})
    a, id0 = await _image(request, image0, image0_id, "image0")
    b, id1 = await _image(request, image1, image1_id, "image1")
    ids = (id0 or image_id(a), id1 or image_id(b))
    decode_s = time.monotonic() - t0
    t_submit = time.monotonic()
    out, jobs, decision = await run_match(
        request.app.state.engine, {"image0": a, "image1": b, "options": kwargs},
        _deadline(request, opts.timeout_s), _admitted(request), request.app.state.seen,
        ids, settings.prepare_split)
    roundtrip = time.monotonic() - t_submit
    metrics = request.app.state.metrics
    timings = {k: float(v) for k, v in out["timings"].items()}
    prepare_s = roundtrip - jobs[-1]["queue"] - jobs[-1]["seconds"] if len(jobs) > 1 else 0.0
    timings.update(decode=decode_s, queue=max(0.0, roundtrip - prepare_s
                                              - timings.get("pipeline", 0.0)))
    if len(jobs) > 1:
        timings["prepare"] = max(0.0, prepare_s)
    metrics.observe_stages(timings)
    metrics.observe_jobs(jobs, decision)
    for job in jobs[:-1]:
        metrics.observe_cache(job["cache_hits"])
    metrics.observe_cache(out["cache_hits"])
    metrics.observe_tiers(out.get("cache_tiers", {}))
    pose = out["pose"]
    mask = pose["inlier_mask"]
    body = {
        "image0": _meta(a, ids[0]), "image1": _meta(b, ids[1]),
        "matches": {"count": int(len(out["points0"])), "points0": out["points0"].tolist(),
                    "points1": out["points1"].tolist(), "confidence": out["confidence"].tolist()},
        "areas": [{"box0": _finite(list(map(float, r["box0"]))), "box1": _finite(list(map(float, r["box1"]))),
                   "score": _finite(r.get("score")), "matches": int(r["n_matches"]), "inliers": int(r["n_inliers"]),
                   "kept": bool(r["kept"]), "status": r["status"],
                   "mean_sampson": _finite(r["mean_sampson"]), "consistency": _finite(r["consistency"]),
                   "window0": r.get("window0") and list(map(float, r["window0"])),
                   "window1": r.get("window1") and list(map(float, r["window1"]))}
                  for r in out["areas"]],
        "n_area_pairs": out["n_area_pairs"], "fallback_used": out["fallback_used"],
        "screened_out": [{**p, "box0": _finite(p["box0"]), "box1": _finite(p["box1"]),
                          "score": _finite(p["score"])} for p in out.get("screened_out", ())],
        "area_used": out.get("area_used", kwargs["area"]), "auto_reason": out.get("auto_reason"),
        "pose": {"model": pose["model"],
                 "R": None if pose["R"] is None else pose["R"].tolist(),
                 "t": None if pose["t"] is None else pose["t"].tolist(),
                 "F": None if pose["F"] is None else pose["F"].tolist(),
                 "n_inliers": int(mask.sum()) if mask is not None else 0,
                 "inlier_mask": None if mask is None else mask.tolist()},
        "cache_hits": _pair_hits(out["cache_hits"], jobs), "settings": {**out["settings"], **{
            k: v for k, v in (("K0", kwargs["K0"]), ("K1", kwargs["K1"]),
                              ("area_conf", kwargs["area_conf"]),
                              ("auto_conf", kwargs.get("auto_conf")),
                              ("fusion_conf", kwargs["fusion_conf"])) if v is not None}},
        "versions": out["versions"], "worker_pid": out["pid"],
        "jobs": jobs,
        "prepare": decision,
    }
    timings["total"] = time.monotonic() - t0
    body["timings"] = timings
    return JSONResponse(body)


@router.post("/v1/images", response_model=ImageResponse, responses=_ERRORS,
             **scoped("match"), summary="Upload an image once, match it by id")
async def upload(request: Request,
                 image: UploadFile = File(description="the image file (as for /v1/match)"),
                 area: str | None = Form(None, description="area method whose per-image products "
                                         "(segmentation, dense descriptor maps) to compute now: "
                                         f"{' or '.join(MATCH_AREAS)} ('auto': the point "
                                         "features only, the areas' when a match asks); "
                                         "default: the service's")):
    """Decode, keep and prepare one image; answers its content id."""
    request.state.t0 = t0 = time.monotonic()
    settings = request.app.state.settings
    area = area or settings.area
    if area not in MATCH_AREAS:
        raise InvalidOption(f"area must be one of {', '.join(MATCH_AREAS)}, got {area!r}",
                            field="area")
    img = await _read(image, "image", request)
    key = await run_in_threadpool(request.app.state.images.put, img)  # Redis: a round trip
    out = await request.app.state.engine.run("prepare", {"image": img, "area": area},
                                             _deadline(request), admitted=_admitted(request))
    # a match with the defaults needs nothing more for this image
    request.app.state.seen.add(SeenImages.key(key, {"area": area, "matcher": settings.matcher,
                                                    "size": settings.size}))
    request.app.state.metrics.observe_cache(out["cache_hits"])
    request.app.state.metrics.observe_tiers(out.get("cache_tiers", {}))
    job = job_record("prepare", out)
    request.app.state.metrics.observe_jobs([job], None)
    return JSONResponse({**_meta(img, key), "area": area, "cache_hits": out["cache_hits"],
                         "seconds": time.monotonic() - t0, "worker_pid": out.get("pid"),
                         "jobs": [job]})


def limits(s) -> dict:
    """Every limit a client can hit, by name (``GET /v1/info``; the OpenAPI description
    lists the same with their defaults)."""
    return {"max_body_bytes": s.max_body_bytes, "max_pixels": s.max_pixels,
            "max_options_bytes": s.max_options_bytes, "max_options_depth": s.max_options_depth,
            "max_size": s.max_size, "max_keypoints": s.max_keypoints,
            "max_form_files": s.max_form_files, "max_form_fields": s.max_form_fields,
            "deadline_s": s.deadline_s, "queue_size": s.queue_size, "workers": s.workers,
            "capacity": s.workers + s.queue_size, "retry_after_s": s.retry_after_s,
            "image_store_bytes": s.image_store_bytes, "max_map_bytes": s.max_map_bytes,
            "loaded_maps": s.loaded_maps, "map_versions": s.map_versions,
            "map_extend_max_images": s.map_extend_max_images,
            "map_extend_deadline_s": s.map_extend_deadline_s,
            "map_max_unpacked_bytes": min(8 * 2 ** 30, 4 * s.max_map_bytes),
            "map_max_ratio": s.map_max_ratio, "map_ratio_free_bytes": 16 * 2 ** 20,
            "map_min_free_bytes": s.map_min_free_bytes}


@router.get("/v1/info", response_model=InfoResponse,
            responses={401: _ERRORS[401], 403: _ERRORS[403]},
            **scoped("match"), summary="Matchers, area methods, limits, versions")
async def info(request: Request):
    s = request.app.state.settings
    engine = request.app.state.engine
    import a2pm
    return {"matchers": list(MATCHERS), "area_methods": list(MATCH_AREAS),
            "defaults": {"area": s.area, "matcher": s.matcher, "size": s.size,
                         "estimator": s.estimator},
            "limits": limits(s),
            "versions": {"a2pm": a2pm.__version__, **engine.versions()},
            "workers": engine.describe(), "coordinates": COORDINATES, "auth": request.app.state.keys.enabled,
            "engine": engine.kind, "shared_store": "redis" if s.redis_url else None}


@router.get("/livez", response_model=HealthResponse, summary="Liveness: the process answers")
async def livez():
    return {"status": "ok"}


@router.get("/readyz", response_model=HealthResponse, responses={503: {"model": ErrorResponse}},
            summary="Readiness: workers up with models loaded and warmed, not draining")
async def readyz(request: Request):
    engine = request.app.state.engine
    body = {"workers": engine.size, "workers_ready": engine.ready_workers,
            "draining": engine.draining, "engine": engine.kind}
    if engine.ready:
        return {"status": "ready", **body}
    why = ("draining" if engine.draining else engine.start_error or
           f"{engine.ready_workers} of {engine.size} workers ready")
    return JSONResponse({**error_body(NotReady.code, f"not ready: {why}"), **body}, status_code=503,
                        headers={"Retry-After": "1"})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}})
async def metrics(request: Request):
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
