"""The client's exception tree, mirroring the service's error codes.

Every error body of the service is ``{"error": {"code", "message", "field"}}``;
:func:`error_from_response` turns it into the matching exception, with
``status``, ``code``, ``message``, ``field`` and ``retry_after`` (seconds or None).
"""

from __future__ import annotations

__all__ = ["A2PMClientError", "TransportError", "APIError", "InvalidInput", "InvalidOption",
           "Unauthorized", "NotFound", "PayloadTooLarge", "UnsupportedMedia", "Overloaded",
           "NotReady", "DeadlineExceeded", "WorkerDied", "ServerError", "InvalidArchive",
           "Conflict", "error_from_response"]


class A2PMClientError(Exception):
    """Base of everything this package raises."""


class TransportError(A2PMClientError):
    """The service could not be reached, or the connection broke (after the retries)."""


class APIError(A2PMClientError):
    """The service answered with an error status."""

    code = "error"

    def __init__(self, message: str, status: int, code: str | None = None,
                 field: str | None = None, retry_after: float | None = None,
                 reason: str | None = None):
        super().__init__(f"{status} {code or self.code}: {message}")
        self.message, self.status, self.field, self.retry_after = message, status, field, retry_after
        self.code = code or self.code
        self.reason = reason  # invalid_archive: why the map archive was refused


class InvalidInput(APIError):        # 400
    code = "invalid_input"


class Unauthorized(APIError):        # 401
    code = "unauthorized"


class NotFound(APIError):            # 404 (an unknown image id)
    code = "not_found"


class PayloadTooLarge(APIError):     # 413
    code = "payload_too_large"


class UnsupportedMedia(APIError):    # 415
    code = "unsupported_media"


class InvalidOption(APIError):       # 422
    code = "invalid_option"


class InvalidArchive(InvalidInput):  # 400 (413 oversize, 409 exists): a refused map archive
    """``reason``: corrupt, truncated, unsafe_path, link, oversize, not_a_map, checksum, exists."""
    code = "invalid_archive"


class Conflict(APIError):            # 409
    code = "conflict"


class ServerError(APIError):         # 5xx
    code = "internal_error"


class WorkerDied(ServerError):       # 502
    code = "worker_died"


class Overloaded(ServerError):       # 503, with Retry-After
    code = "overloaded"


class NotReady(ServerError):         # 503
    code = "not_ready"


class DeadlineExceeded(ServerError):  # 504
    code = "deadline_exceeded"


_BY_CODE = {cls.code: cls for cls in (InvalidInput, Unauthorized, NotFound, PayloadTooLarge,
                                      InvalidArchive,
                                      UnsupportedMedia, InvalidOption, ServerError, WorkerDied,
                                      Overloaded, NotReady, DeadlineExceeded)}
_BY_STATUS = {400: InvalidInput, 401: Unauthorized, 404: NotFound, 409: Conflict,
              413: PayloadTooLarge,
              415: UnsupportedMedia, 422: InvalidOption, 429: Overloaded, 502: WorkerDied,
              503: Overloaded, 504: DeadlineExceeded}


def error_from_response(response) -> APIError:
    """The exception for an error response (an ``httpx.Response``)."""
    code = field = reason = None
    message = response.text[:500] or response.reason_phrase
    try:
        err = response.json().get("error") or {}
        code, message, field = err.get("code"), err.get("message", message), err.get("field")
        reason = err.get("reason")
    except (ValueError, AttributeError):
        pass
    retry = response.headers.get("Retry-After")
    try:
        retry_after = float(retry) if retry is not None else None
    except ValueError:
        retry_after = None
    cls = _BY_CODE.get(code) or _BY_STATUS.get(response.status_code) or (
        ServerError if response.status_code >= 500 else APIError)
    return cls(message, response.status_code, code, field, retry_after, reason)
