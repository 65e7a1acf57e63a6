"""Request-body size limit (413) and admission (503) as plain ASGI middlewares.

A declared ``Content-Length`` over the limit is answered at once, before any of
the body is read; a body without one (chunked) is counted as it streams and cut
off with :class:`BodyTooLarge` the moment it passes the limit.

:class:`Admission` decides, from the request line alone, whether a request that
needs a worker gets a place (:meth:`service.engine.Engine.admit`): one that does
not is answered 503 with ``Retry-After`` before its body (its images) is read or
decoded; one that does holds its place until its answer is sent.
"""

from __future__ import annotations

import json

from .errors import PayloadTooLarge, ServiceError, error_body

__all__ = ["Admission", "BodyLimit", "BodyTooLarge", "send_error"]


class BodyTooLarge(PayloadTooLarge):
    pass


async def send_error(send, err: ServiceError, headers: dict | None = None) -> None:
    """Answer ``err`` in the one error shape, straight from a middleware."""
    body = json.dumps(error_body(err.code, err.message, err.field)).encode()
    extra = {**err.headers, **(headers or {})}
    await send({"type": "http.response.start", "status": err.status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            *((k.lower().encode(), str(v).encode()) for k, v in extra.items())]})
    await send({"type": "http.response.body", "body": body})


class Admission:
    """Admit ``POST`` requests to ``paths`` (those that run on a worker) before their body is read.

    ``engine.admit()`` answers None (admitted: ``scope["state"]["admitted"]`` is set, and the
    place is given back when the app returns) or the error to send at once (503).
    """

    def __init__(self, app, engine, paths: tuple[str, ...]):
        self.app, self.engine, self.paths = app, engine, frozenset(paths)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"] not in self.paths:
            return await self.app(scope, receive, send)
        refusal = self.engine.admit()
        if refusal is not None:
            return await send_error(send, refusal)
        scope.setdefault("state", {})["admitted"] = True
        try:
            await self.app(scope, receive, send)
        finally:
            self.engine.release()


_FIELDS = {"max_map_bytes": "archive"}


class BodyLimit:
    """``max_bytes`` per request body; ``paths``: ``{path: (max_bytes, name)}`` for the POST
    routes with a limit of their own (``/v1/maps``: ``max_map_bytes``)."""

    def __init__(self, app, max_bytes: int, paths: dict | None = None):
        self.app = app
        self.default = (max_bytes, "max_body_bytes")
        self.paths = dict(paths or {})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit, limit_name = (self.paths.get(scope["path"], self.default)
                             if scope["method"] == "POST" else self.default)
        text = f"the request body is larger than the limit of {limit} bytes ({limit_name})"
        field = _FIELDS.get(limit_name)
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > limit:
            await send_error(send, PayloadTooLarge(text, field=field), {"connection": "close"})
            return
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(text, field=field)
            return message

        await self.app(scope, counted, send)
