"""The localization routes: ``/v1/maps`` (upload, list), ``/v1/maps/{id}`` (read with its
versions, delete), ``/v1/maps/{id}/rollback`` and ``/v1/localize``.

Maps live in the maps dir (:class:`service.maps.MapRegistry`); a query runs on a worker
(Ray: a matcher replica) as the ``localize`` job (:mod:`service.localizers`), which loads
the map once and keeps it for the requests after.
"""

from __future__ import annotations

import shutil
import time

from fastapi import APIRouter, File, Form, Request, UploadFile
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from .errors import InvalidInput
from .images import decode_upload
from .routes import (OPTIONS_SCHEMA_EXTRA, _admitted, _deadline, _finite, _image, _meta,
                     _parse_options, scoped)
from .schemas import (ErrorResponse, LocalizeOptions, LocalizeResponse, MapOut, MapsResponse,
                      MapUploadResponse)

__all__ = ["router", "LOCALIZE_OPTIONS_SCHEMA_EXTRA"]

router = APIRouter()

LOCALIZE_OPTIONS_SCHEMA_EXTRA = {**OPTIONS_SCHEMA_EXTRA, "contentSchema": {
    "$ref": "#/components/schemas/LocalizeOptions"}}


def _errors(*codes) -> dict:
    what = {400: "a refused map archive (error.reason: corrupt, truncated, unsafe_path, link, "
                 "not_a_map, checksum) or a missing / empty file",
            401: "missing or wrong X-API-Key",
            403: "the key lacks the route's scope (x-a2pm-scope: admin for map changes)",
            404: "unknown map id (field map) or image id (field image_id)",
            409: "the map id is taken and replace is false (error.reason exists); rollback: "
                 "no earlier version kept",
            413: "the archive (max_map_bytes) or the query image is too large, or the "
                 "archive unpacks past its limits (map_max_unpacked_bytes, map_max_ratio: "
                 "GET /v1/info)",
            507: "the maps dir's disk would keep less than map_min_free_bytes (error.reason "
                 "no_space); the map that had the id stays",
            415: "the query is not an image the decoder reads",
            422: "unknown or malformed option (the field is named)",
            502: "the worker running the request died (it is replaced)",
            503: "overloaded (Retry-After) or not ready",
            504: "deadline exceeded"}
    return {c: {"model": ErrorResponse, "description": what[c]} for c in codes}


def _public(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "path"}  # no server paths in answers


@router.post("/v1/maps", response_model=MapUploadResponse,
             responses=_errors(400, 401, 403, 409, 413, 422, 507), **scoped("admin"),
             summary="Upload a map archive (a2pm map pack)")
async def upload_map(request: Request,
                     archive: UploadFile = File(description="the map as `a2pm map pack MAP` "
                                                "writes it (a tar.gz of one map folder); at "
                                                "most max_map_bytes (GET /v1/info)"),
                     map_id: str | None = Form(None, alias="id",
                                               description="the map's id (letters, digits, "
                                               "'.', '_', '-'); default: the archive's folder "
                                               "name"),
                     replace: bool = Form(True, description="replace a map with this id (else "
                                          "409)")):
    """Unpack and check the archive beside the maps (every path, every sha256 against its
    map.json), then register it under its id, atomically: a refused archive changes nothing
    and the map that had the id before stays."""
    t0 = time.monotonic()
    registry = request.app.state.maps
    tmp = registry.tmp_path("upload")

    def save():
        with open(tmp, "wb") as f:
            archive.file.seek(0)
            shutil.copyfileobj(archive.file, f, 1 << 20)
    try:
        await run_in_threadpool(save)
        summary, replaced = await run_in_threadpool(registry.add, tmp, map_id, replace)
    finally:
        tmp.unlink(missing_ok=True)
    return JSONResponse({**_public(summary), "replaced": replaced,
                         "seconds": time.monotonic() - t0})


@router.get("/v1/maps", response_model=MapsResponse, responses=_errors(401),
            **scoped("match"), summary="The maps: id, images, reconstructions, "
                                                         "matcher, settings")
async def list_maps(request: Request):
    maps = await run_in_threadpool(request.app.state.maps.list)
    return {"maps": [_public(m) for m in maps]}


@router.get("/v1/maps/{map_id}", response_model=MapOut, responses=_errors(401, 404),
            **scoped("match"), summary="One map, with its versions")
async def get_map(request: Request, map_id: str):
    """The map served now (``version``, ``checksum``) and the versions kept (``history``:
    time, source, images, images added), oldest first."""
    return _public(await run_in_threadpool(request.app.state.maps.get, map_id, "map", True))


@router.post("/v1/maps/{map_id}/rollback", response_model=MapOut,
             responses=_errors(401, 403, 404, 409), **scoped("admin"),
             summary="Go back one version of a map")
async def rollback_map(request: Request, map_id: str):
    """Serve the version before the current one again (atomically: a query in flight
    finishes on the version it started with), and drop the current one. 409 when no
    earlier version is kept (``map_versions``, GET /v1/info)."""
    return _public(await run_in_threadpool(request.app.state.maps.rollback, map_id))


@router.delete("/v1/maps/{map_id}", response_model=MapOut, responses=_errors(401, 403, 404),
               **scoped("admin"), summary="Delete a map (answers what it was)")
async def delete_map(request: Request, map_id: str):
    return _public(await run_in_threadpool(request.app.state.maps.delete, map_id))


@router.post("/v1/localize", response_model=LocalizeResponse,
             responses=_errors(400, 401, 404, 413, 415, 422, 502, 503, 504),
             **scoped("match"), summary="Localize a query image in a map")
async def localize(request: Request,
                   map_id: str = Form(alias="map", description="the map's id (GET /v1/maps)"),
                   image: UploadFile | None = File(None, description="the query image (as for "
                                                   "/v1/match; its EXIF focal length is used "
                                                   "when options.K is not given)"),
                   image_id: str | None = Form(None, description="instead of image: an id from "
                                               "POST /v1/images"),
                   options: str | None = Form(None, description="a JSON object: "
                                              + ", ".join(LocalizeOptions.model_fields)
                                              + " (schema LocalizeOptions)",
                                              json_schema_extra=LOCALIZE_OPTIONS_SCHEMA_EXTRA)):
    """The query camera's pose in the map (``localized: true``, ``cam_from_world``), or
    ``localized: false`` with the reason (too few matches, correspondences or inliers: a
    200, not an error)."""
    request.state.t0 = t0 = time.monotonic()
    app = request.app
    settings = app.state.settings
    opts = _parse_options(options, settings, LocalizeOptions)
    the_map = await run_in_threadpool(app.state.maps.get, map_id, "map")
    exif = None
    if image is not None:
        if image_id:
            raise InvalidInput("give either image or image_id, not both", field="image")
        exif = await image.read()
        async with app.state.decode_slots:
            img = await run_in_threadpool(decode_upload, exif, "image", settings.max_pixels)
        key = None
    else:
        img, key = await _image(request, None, image_id, "image")
    decode_s = time.monotonic() - t0
    live = await run_in_threadpool(app.state.maps.live)
    payload = {"map": the_map["id"], "checksum": the_map["checksum"], "path": the_map["path"],
               "live": live, "image": img, "K": opts.K, "exif": exif,
               "options": opts.model_dump(exclude={"K", "timeout_s"}, exclude_none=True),
               "loaded_maps": settings.loaded_maps}
    t_submit = time.monotonic()
    out = await app.state.engine.run("localize", payload, _deadline(request, opts.timeout_s),
                                     admitted=_admitted(request))
    roundtrip = time.monotonic() - t_submit
    timings = {k: float(v) for k, v in out["timings"].items()}
    worked = timings.get("total", 0.0) + timings.get("load", 0.0)
    timings.update(decode=decode_s, queue=max(0.0, roundtrip - worked),
                   total=time.monotonic() - t0)
    app.state.metrics.observe_localize(timings, bool(out["localized"]))
    body = {k: out.get(k) for k in ("localized", "reason", "cam_from_world", "inliers",
                                    "n_correspondences", "model", "intrinsics_source", "K",
                                    "retrieved", "db_images", "settings")}
    body.update(map=the_map["id"], checksum=the_map["checksum"], image=_meta(img, key),
                timings=timings, worker_pid=out.get("pid"))
    return JSONResponse(_finite(body))
