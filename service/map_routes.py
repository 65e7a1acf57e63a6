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

from .errors import InvalidInput, InvalidOption
from .images import decode_upload
from .routes import (OPTIONS_SCHEMA_EXTRA, _admitted, _deadline, _finite, _image, _meta,
                     _parse_options, scoped)
from .schemas import (ErrorResponse, ExtendOptions, LocalizeOptions, LocalizeResponse,
                      MapExtendResponse, MapOut, MapsResponse, MapUploadResponse)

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
                 "no earlier version kept; images: the map is being extended by another "
                 "request (reason extending) or changed during the extension (reason "
                 "changed)",
            413: "the archive (max_map_bytes) or the query image is too large, or the "
                 "archive unpacks past its limits (map_max_unpacked_bytes, map_max_ratio: "
                 "GET /v1/info)",
            507: "the maps dir's disk would keep less than map_min_free_bytes, or is full "
                 "(error.reason no_space); the map that had the id stays as it was",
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
        import errno

        from a2pm.errors import ArchiveError
        archive.file.seek(0, 2)
        registry.check_space(archive.file.tell(), field="archive")  # its copy, first
        archive.file.seek(0)
        try:
            with open(tmp, "wb") as f:
                shutil.copyfileobj(archive.file, f, 1 << 20)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise ArchiveError("the maps dir's disk is full: the upload could not be "
                                   "stored (the map that had the id stays)",
                                   reason="no_space", field="archive") from None
            raise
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


EXTEND_FORM = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["images"],
    "properties": {
        "images": {"type": "array", "items": {"type": "string", "format": "binary"},
                   "description": "the new images (the field repeated; each file's name is "
                                  "its name in the map): at most map_extend_max_images "
                                  "(GET /v1/info), max_body_bytes together"},
        "options": {"type": "string", "description": "a JSON object: "
                    + ", ".join(ExtendOptions.model_fields) + " (schema ExtendOptions)",
                    "contentMediaType": "application/json",
                    "contentSchema": {"$ref": "#/components/schemas/ExtendOptions"}}}}}}}}


@router.post("/v1/maps/{map_id}/images", response_model=MapExtendResponse,
             responses=_errors(400, 401, 403, 404, 409, 413, 415, 422, 502, 503, 504, 507),
             **scoped("admin", EXTEND_FORM),
             summary="Add images to a map (a new version)")
async def extend_map(request: Request, map_id: str):
    """Each image is localized in the map, then registered: its keypoints, its observations
    of the map's 3D points, new 3D points triangulated with its database images, a bundle
    adjustment of its pose and points (the map's frame stays), the retrieval index grown.
    The grown map becomes the map's next version atomically (queries in flight finish on the
    version they started with).  An image that does not localize, a copy of a map image or a
    taken name is not added and ``refused`` says why; a non-image fails the request (415)
    before any work.  One extension of a map at a time: a second one at once gets 409
    (reason ``extending``)."""
    t0 = request.state.t0 = time.monotonic()
    app = request.app
    settings = app.state.settings
    registry = app.state.maps
    the_map = await run_in_threadpool(registry.get, map_id, "map")
    limit = settings.map_extend_max_images
    try:
        form = await request.form(max_files=limit, max_fields=settings.max_form_fields,
                                  max_part_size=settings.max_body_bytes)
    except Exception as exc:  # noqa: BLE001 - starlette's MultiPartException and friends
        raise InvalidInput(f"the request must be a multipart form with at most {limit} "
                           f"images: {exc}", field="images") from None
    files = [f for f in form.getlist("images") if hasattr(f, "read")]
    unknown = sorted(set(form.keys()) - {"images", "options"})
    if unknown:
        raise InvalidInput(f"unknown form field(s) {', '.join(unknown)}; allowed: images, "
                           "options", field=unknown[0])
    if not files:
        raise InvalidInput("send one or more images in the field 'images'", field="images")
    opts = _parse_options(form.get("options"), settings, ExtendOptions)
    from a2pm.errors import InputError
    from a2pm.localize.maps import check_name
    images, names = [], set()
    for i, f in enumerate(files):
        field = f"images[{i}]"
        name = (f.filename or "").strip()
        try:
            check_name(name, field=field)
        except InputError:  # an unsafe or missing name
            raise InvalidInput(f"{field}: the file name {name!r} cannot name a map image "
                               "(a relative path without '..')", field=field) from None
        if name in names:
            raise InvalidInput(f"{field}: the name {name!r} is sent twice", field=field)
        names.add(name)
        data = await f.read()
        if not data:
            raise InvalidInput(f"{field}: the file {name!r} is empty", field=field)
        async with app.state.decode_slots:  # a non-image: 415 before any work
            await run_in_threadpool(decode_upload, data, field, settings.max_pixels)
        K = (opts.K or {}).get(name)
        images.append([name, data, K])
    unmatched = sorted(set(opts.K or {}) - names)
    if unmatched:
        raise InvalidOption(f"options.K names {unmatched[0]!r}, which is not a file sent",
                            field="options.K")
    await run_in_threadpool(registry.check_space,
                            the_map["bytes"] + sum(len(d) for _, d, _ in images))
    out_dir = registry.tmp_path(f"extend-{map_id}")
    payload = {"map": the_map["id"], "path": the_map["path"], "out": str(out_dir),
               "images": images,
               "options": opts.model_dump(exclude={"K"}, exclude_none=True)}
    deadline = t0 + settings.map_extend_deadline_s
    with registry.extending(map_id):
        try:
            out = await app.state.engine.run("extend", payload, deadline)
        except BaseException:
            registry.remove_later(out_dir)  # a worker may still be writing it
            raise
        if out["written"]:
            summary = await run_in_threadpool(registry.commit, map_id, the_map["checksum"],
                                              out_dir, "extend")
        else:
            summary = await run_in_threadpool(registry.get, map_id, "map", True)
    body = {**_public(summary), "added": out["added"], "refused": out["refused"],
            "points_added": out["points_added"],
            "reprojection_error_px": out["reprojection_error_px"],
            "extended": bool(out["written"]), "seconds": time.monotonic() - t0}
    return JSONResponse(_finite(body))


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
