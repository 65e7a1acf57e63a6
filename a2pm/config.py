"""Configuration convention: a class-level ``default_conf`` merged with overrides.

The merge returns a new read-only mapping and never mutates the defaults.  An
override naming a key that the defaults do not have is an error (a typo must
not be silently ignored), and so is a value of another type than the default's
(ints are accepted where floats are expected).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any, Mapping

from .errors import ConfigError

__all__ = ["merge_conf"]


def _check_type(key: str, default: Any, value: Any) -> Any:
    if default is None or value is None:
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"'{key}' must be true or false, got {value!r}", field=key)
        return value
    if isinstance(default, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, int) and isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(default, (list, tuple)) and isinstance(value, (list, tuple)):
        return tuple(value)
    if isinstance(default, type(value)) or isinstance(value, type(default)):
        return value
    raise ConfigError(
        f"'{key}' must be of type {type(default).__name__}, got {value!r}", field=key
    )


def merge_conf(defaults: Mapping[str, Any], overrides: Mapping[str, Any] | None = None,
               owner: str = "") -> Mapping[str, Any]:
    """Return ``defaults`` updated with ``overrides`` as a new read-only mapping."""
    merged = dict(defaults)
    for key, value in (overrides or {}).items():
        if key not in defaults:
            allowed = ", ".join(sorted(defaults))
            where = f" of {owner}" if owner else ""
            raise ConfigError(f"unknown setting '{key}'{where}; allowed: {allowed}", field=key)
        merged[key] = _check_type(key, defaults[key], value)
    return MappingProxyType(merged)
