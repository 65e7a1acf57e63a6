"""The value codec: a cached value as a self-checking blob, and back.

Integrity
    Every stored blob carries a blake2b digest of its body.  A blob whose digest,
    magic or length does not match (a truncated file, flipped bits, an older
    format) is logged, dropped and reported as a miss, so the caller recomputes;
    it never raises and never returns a wrong value.  (Here :func:`decode_value`
    raises :class:`CorruptEntry`; the cache turns that into the miss.)
Serialization
    numpy arrays go into an ``.npz`` archive loaded with ``allow_pickle=False``;
    everything else (dicts, lists, tuples, scalars, bytes, frozen dataclasses)
    is described by a JSON document referring to those arrays.  Unlike pickle,
    loading a blob never runs code, so a cache directory shared between users or
    machines cannot be turned into code execution.  Dataclasses are rebuilt only
    from modules listed in ``trusted_modules`` (default: ``a2pm``).

A blob is ``_MAGIC``, the blake2b digest (``_DIGEST_SIZE`` bytes) of the body,
then the body: the JSON document's length (``_HEADER``), the document, and the
``.npz`` archive of its arrays when there are any.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import struct
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = ["CorruptEntry", "decode_value", "encode_value"]

_MAGIC = b"A2PMC\x01"  # format name and version; another version reads as corrupt
_DIGEST_SIZE = 32
_HEADER = struct.Struct("<Q")  # length of the JSON document


class CorruptEntry(ValueError):
    """A stored blob failed its integrity check (raised by :func:`decode_value`)."""


def _encode(obj: Any, arrays: list) -> Any:
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError("cannot cache a numpy array of dtype=object")
        arrays.append(obj)
        return {"$nd": len(arrays) - 1}
    if isinstance(obj, np.generic):
        arrays.append(np.asarray(obj))
        return {"$np": len(arrays) - 1}
    if isinstance(obj, (bytes, bytearray)):
        arrays.append(np.frombuffer(bytes(obj), dtype=np.uint8))
        return {"$bytes": len(arrays) - 1}
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return {"$tuple": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, arrays) for v in obj]
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"cannot cache a dict with a non-string key {k!r}")
            out[k] = _encode(v, arrays)
        # A dict whose keys look like our markers is wrapped so it cannot be misread.
        return {"$dict": out} if any(k.startswith("$") for k in out) else out
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        if "<locals>" in cls.__qualname__:
            raise TypeError(f"cannot cache an instance of the local class {cls.__qualname__}")
        fields = {f.name: _encode(getattr(obj, f.name), arrays)
                  for f in dataclasses.fields(obj) if f.init}
        return {"$dc": f"{cls.__module__}:{cls.__qualname__}", "fields": fields}
    raise TypeError(f"cannot cache a value of type {type(obj).__name__}")


def _trusted(module: str, trusted: Iterable[str]) -> bool:
    return any(module == t or module.startswith(t + ".") for t in trusted)


def _decode(obj: Any, arrays: list, trusted: tuple[str, ...]) -> Any:
    if isinstance(obj, list):
        return [_decode(v, arrays, trusted) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if len(obj) == 1:
        (tag, val), = obj.items()
        if tag == "$nd":
            return arrays[val]
        if tag == "$np":
            return arrays[val][()]
        if tag == "$bytes":
            return arrays[val].tobytes()
        if tag == "$tuple":
            return tuple(_decode(v, arrays, trusted) for v in val)
        if tag == "$dict":
            return {k: _decode(v, arrays, trusted) for k, v in val.items()}
    if set(obj) == {"$dc", "fields"}:
        module, _, qualname = obj["$dc"].partition(":")
        if not _trusted(module, trusted):
            raise CorruptEntry(f"dataclass from untrusted module {module!r}")
        target: Any = importlib.import_module(module)
        for part in qualname.split("."):
            target = getattr(target, part)
        if not (isinstance(target, type) and dataclasses.is_dataclass(target)):
            raise CorruptEntry(f"{obj['$dc']} is not a dataclass")
        return target(**{k: _decode(v, arrays, trusted) for k, v in obj["fields"].items()})
    return {k: _decode(v, arrays, trusted) for k, v in obj.items()}


def encode_value(value: Any) -> bytes:
    """Serialize ``value`` to a self-checking blob (magic, blake2b digest, body)."""
    arrays: list = []
    doc = json.dumps(_encode(value, arrays), separators=(",", ":")).encode()
    buf = io.BytesIO()
    buf.write(_HEADER.pack(len(doc)))
    buf.write(doc)
    if arrays:
        np.savez(buf, *arrays)
    body = buf.getvalue()
    return _MAGIC + hashlib.blake2b(body, digest_size=_DIGEST_SIZE).digest() + body


def _verified_body(blob: Any) -> memoryview:
    if not isinstance(blob, (bytes, bytearray)):
        raise CorruptEntry(f"stored value is a {type(blob).__name__}, not bytes")
    head = len(_MAGIC) + _DIGEST_SIZE
    if len(blob) < head + _HEADER.size or blob[:len(_MAGIC)] != _MAGIC:
        raise CorruptEntry("bad magic or truncated header")
    body = memoryview(blob)[head:]
    if hashlib.blake2b(body, digest_size=_DIGEST_SIZE).digest() != blob[len(_MAGIC):head]:
        raise CorruptEntry("checksum mismatch")
    return body


def decode_value(blob: bytes, trusted_modules: Iterable[str] = ("a2pm",)) -> Any:
    """Inverse of :func:`encode_value`; arrays come back read-only.

    Raises :class:`CorruptEntry` when the blob fails its integrity check.
    """
    body = _verified_body(blob)
    (n,) = _HEADER.unpack_from(body)
    try:
        doc = json.loads(bytes(body[_HEADER.size:_HEADER.size + n]))
        arrays = []
        rest = body[_HEADER.size + n:]
        if len(rest):
            with np.load(io.BytesIO(bytes(rest)), allow_pickle=False) as npz:
                arrays = [npz[f"arr_{i}"] for i in range(len(npz.files))]
        for arr in arrays:
            arr.flags.writeable = False
        return _decode(doc, arrays, tuple(trusted_modules))
    except CorruptEntry:
        raise
    except Exception as exc:  # a valid digest over an unreadable body: still never crash
        raise CorruptEntry(f"undecodable body: {exc}") from exc
