"""Request-body size limit (413) as a plain ASGI middleware.

A declared ``Content-Length`` over the limit is answered at once, before any of
the body is read; a body without one (chunked) is counted as it streams and cut
off with :class:`BodyTooLarge` the moment it passes the limit.
"""

from __future__ import annotations

import json

from .errors import PayloadTooLarge, error_body

__all__ = ["BodyLimit", "BodyTooLarge"]


class BodyTooLarge(PayloadTooLarge):
    pass


class BodyLimit:
    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    def _message(self) -> str:
        return f"the request body is larger than the limit of {self.max_bytes} bytes"

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > self.max_bytes:
            body = json.dumps(error_body("payload_too_large", self._message())).encode()
            await send({"type": "http.response.start", "status": 413,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"content-length", str(len(body)).encode()),
                                    (b"connection", b"close")]})
            await send({"type": "http.response.body", "body": body})
            return
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self._message())
            return message

        await self.app(scope, counted, send)
