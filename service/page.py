"""The match viewer page: ``GET /`` and ``GET /ui`` (the page), ``GET /ui/<file>`` (its script
and style), plain files of :data:`UI_DIR` shipped in the package (no build step, nothing
fetched at run time).

The page is a client of the public API like any other: it calls ``/v1/info``, ``/v1/images``
and ``/v1/match`` from the browser, sending the API key the person typed as ``X-API-Key``.
So these routes need no key (the files hold nothing but the page), stay out of the OpenAPI
document (``include_in_schema=False``), read no request body and use no worker: the limits
and the admission of the API routes are untouched.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import Response

from .errors import NotFound

__all__ = ["router", "UI_DIR", "UI_FILES"]

UI_DIR = Path(__file__).resolve().parent / "ui"

#: the files served, by name, and their media types (nothing else under UI_DIR is)
UI_FILES = {"index.html": "text/html; charset=utf-8",
            "app.js": "text/javascript; charset=utf-8",
            "draw.js": "text/javascript; charset=utf-8",
            "style.css": "text/css; charset=utf-8"}

#: choice: the page's own files only, no inline script, images from blob: URLs (the chosen
#: files), API calls to this origin only
_HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff",
            "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; "
                                       "style-src 'self'; script-src 'self'; "
                                       "connect-src 'self'; frame-ancestors 'none'",
            "Referrer-Policy": "no-referrer"}

router = APIRouter(include_in_schema=False)


def _file(name: str) -> Response:
    media = UI_FILES.get(name)
    if media is None:
        raise NotFound(f"no such file of the page: {name!r}")
    return Response((UI_DIR / name).read_bytes(), media_type=media, headers=_HEADERS)


@router.get("/")
@router.get("/ui")
@router.get("/ui/")
async def page():
    return _file("index.html")


@router.get("/ui/{name}")
async def page_file(name: str):
    return _file(name)
