"""One exception tree for the whole library.

Every error carries a machine-readable ``code``, the ``field`` it is about (when
one applies) and the HTTP ``status`` a service should answer with, so that the
command line, the service and the client all speak of the same failure the same
way.  Validation raises one of these; it never uses ``assert``.
"""

from __future__ import annotations

__all__ = ["A2PMError", "InputError", "ConfigError", "ModelError", "DataError", "ArchiveError"]


class A2PMError(Exception):
    """Base class of every error a2pm raises on purpose."""

    code = "a2pm_error"
    status = 500

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field

    def to_dict(self) -> dict:
        return {"code": self.code, "message": self.message, "field": self.field}


class InputError(A2PMError):
    """The caller's data is wrong: an unreadable image, a matrix of the wrong shape."""

    code = "invalid_input"
    status = 400


class ConfigError(A2PMError):
    """An unknown option, an unknown method name, a value out of range."""

    code = "invalid_option"
    status = 422


class ModelError(A2PMError):
    """A model or its weights cannot be loaded."""

    code = "model_error"
    status = 500


class DataError(A2PMError):
    """An evaluation manifest or a file it names is missing or malformed."""

    code = "invalid_data"
    status = 400


class ArchiveError(InputError):
    """A map archive refused (:func:`a2pm.localize.unpack`); ``reason`` says why: corrupt,
    truncated, unsafe_path, link, oversize (HTTP 413), not_a_map, checksum, exists (409),
    no_space (507)."""

    code = "invalid_archive"

    def __init__(self, message: str, reason: str, field: str | None = "archive"):
        super().__init__(message, field=field)
        self.reason = reason
        self.status = {"oversize": 413, "exists": 409, "no_space": 507}.get(reason, 400)

    def to_dict(self) -> dict:
        return {**super().to_dict(), "reason": self.reason}
