"""Content keys: what makes two cache lookups the same question.

An entry's key is a content hash of the input (image pixels or bytes) together
with the producer's name, settings and model version (:func:`content_key`), so
a hit is only ever the answer to the very same question.  Settings are first
brought to plain JSON types (:func:`_canonical`), so equal settings always hash
the same; the cache directory itself defaults to :func:`default_cache_dir`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError, InputError

__all__ = ["content_key", "default_cache_dir"]


def default_cache_dir() -> Path:
    """``$A2PM_CACHE_DIR``, else ``$XDG_CACHE_HOME/a2pm``, else ``~/.cache/a2pm``."""
    env = os.environ.get("A2PM_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "a2pm"


def _canonical(obj: Any, path: str) -> Any:
    """Settings as plain JSON types, so equal settings always hash the same."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else {"float": repr(obj)}
    if isinstance(obj, np.generic):
        return _canonical(obj.item(), path)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ConfigError(f"settings key {k!r} at {path or 'top level'} must be a string",
                                  field="settings")
            out[k] = _canonical(v, f"{path}.{k}" if path else k)
        return out
    if isinstance(obj, (list, tuple)):
        return [_canonical(v, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray) and not obj.dtype.hasobject:
        arr = np.ascontiguousarray(obj)
        return {"ndarray": hashlib.blake2b(arr.data, digest_size=16).hexdigest(),
                "dtype": arr.dtype.str, "shape": list(arr.shape)}
    raise ConfigError(f"setting {path or '(top level)'} of type {type(obj).__name__} "
                      "cannot be part of a cache key", field="settings")


def _update(h, tag: bytes, data: bytes | memoryview) -> None:
    # Length-prefixed fields: no two different inputs can produce the same stream.
    h.update(tag)
    h.update(len(data).to_bytes(8, "little"))
    h.update(data)


def content_key(image: np.ndarray | bytes, producer: str, settings: Mapping[str, Any] | None,
                version: str) -> str:
    """A 64-hex-digit blake2b key for ``producer(image; settings)`` at ``version``.

    An array is hashed with its dtype and shape (the same bytes as another shape
    are another key); bytes (an encoded file) are hashed as they are.  The same
    image as decoded pixels and as file bytes gives two different keys: pick one
    form per producer.
    """
    if not isinstance(producer, str) or not producer:
        raise InputError("producer must be a non-empty string", field="producer")
    if not isinstance(version, str):
        raise InputError("version must be a string", field="version")
    h = hashlib.blake2b(digest_size=32, person=b"a2pm.cache.key")
    if isinstance(image, np.ndarray):
        if image.dtype.hasobject:
            raise InputError("image must be a numeric array, not dtype=object", field="image")
        arr = np.ascontiguousarray(image)
        _update(h, b"kind", b"ndarray")
        _update(h, b"dtype", arr.dtype.str.encode())
        _update(h, b"shape", json.dumps(list(arr.shape)).encode())
        _update(h, b"data", arr.reshape(-1).view(np.uint8).data if arr.size else b"")
    elif isinstance(image, (bytes, bytearray, memoryview)):
        _update(h, b"kind", b"bytes")
        _update(h, b"data", bytes(image))
    else:
        raise InputError(f"image must be a numpy array or bytes, got {type(image).__name__}",
                         field="image")
    _update(h, b"producer", producer.encode())
    _update(h, b"version", version.encode())
    text = json.dumps(_canonical(dict(settings or {}), ""), sort_keys=True,
                      separators=(",", ":"), ensure_ascii=True)
    _update(h, b"settings", text.encode())
    return h.hexdigest()
