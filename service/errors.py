"""The service's errors and the one shape every error body has.

``{"error": {"code": str, "message": str, "field": str | null}}``.  Library errors
(:mod:`a2pm.errors`) carry their own ``code``, ``field`` and HTTP ``status``; the
service adds the codes below for what only a service can get wrong.
"""

from __future__ import annotations

from a2pm.errors import A2PMError

__all__ = ["ServiceError", "Unauthorized", "Forbidden", "NotFound", "Conflict", "PayloadTooLarge",
           "UnsupportedMedia", "InvalidOption", "Overloaded", "DeadlineExceeded", "WorkerDied", "NotReady",
           "error_body", "from_library"]


class ServiceError(Exception):
    """An HTTP error with a machine-readable code; ``headers`` go into the response."""

    code = "internal_error"
    status = 500
    reason: str | None = None

    def __init__(self, message: str, field: str | None = None, headers: dict | None = None,
                 reason: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field
        self.headers = headers or {}
        if reason is not None:
            self.reason = reason


class InvalidInput(ServiceError):
    code, status = "invalid_input", 400


class Unauthorized(ServiceError):
    code, status = "unauthorized", 401


class Forbidden(ServiceError):
    code, status = "forbidden", 403


class NotFound(ServiceError):
    code, status = "not_found", 404


class Conflict(ServiceError):
    code, status = "conflict", 409


class PayloadTooLarge(ServiceError):
    code, status = "payload_too_large", 413


class UnsupportedMedia(ServiceError):
    code, status = "unsupported_media", 415


class InvalidOption(ServiceError):
    code, status = "invalid_option", 422


class Internal(ServiceError):
    code, status = "internal_error", 500


class WorkerDied(ServiceError):
    code, status = "worker_died", 502


class Overloaded(ServiceError):
    code, status = "overloaded", 503


class NotReady(ServiceError):
    code, status = "not_ready", 503


class DeadlineExceeded(ServiceError):
    code, status = "deadline_exceeded", 504


def _text(value: str | None) -> str | None:
    """Encodable as UTF-8: a lone surrogate from a client's JSON escapes is written \\udxxx."""
    return value if value is None else value.encode("utf-8", "backslashreplace").decode("utf-8")


def error_body(code: str, message: str, field: str | None = None,
               reason: str | None = None) -> dict:
    body = {"code": code, "message": _text(message), "field": _text(field)}
    if reason is not None:  # invalid_archive: why (a2pm.errors.ArchiveError.reason)
        body["reason"] = reason
    return {"error": body}


def from_library(exc: A2PMError | dict) -> ServiceError:
    """A :class:`ServiceError` with the code, field and status of a library error
    (or of its ``to_dict()`` plus ``status``, as a worker sends it back)."""
    d = exc if isinstance(exc, dict) else {**exc.to_dict(), "status": exc.status}
    err = ServiceError(d["message"], d.get("field"))
    err.code, err.status = d["code"], int(d.get("status", 500))
    err.reason = d.get("reason")
    return err
