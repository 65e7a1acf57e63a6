"""A content-addressed cache: an in-memory LRU in front of an on-disk store.

Used for segmentations now and for feature maps later.  An entry's key is a
content hash of the input (image pixels or bytes) together with the producer's
name, settings and model version (:func:`content_key`), so a hit is only ever
the answer to the very same question.

Storage
    The disk tier is a :class:`diskcache.Cache` (SQLite index plus one file per
    large value).  diskcache writes a value to a fresh file and only then commits
    the index row in a transaction, so readers see the old entry or the new one,
    never half of one; it is safe for several processes and threads at once, and
    it evicts (least recently used) when the store grows past ``size_limit``.
Shared tier (``redis_url``)
    With a Redis URL the lookup order is memory, Redis, disk: the blob (the same
    self-checking format, verified the same way) is written to Redis with a TTL
    (``redis_ttl_s``) beside the disk, a disk hit that Redis missed is copied up,
    and the lease of :meth:`Cache.get_or_compute` is taken in Redis (``SET NX EX``),
    so that no two processes or machines sharing the Redis compute the same key
    twice.  Redis is bounded by its own ``maxmemory`` with ``allkeys-lru`` (every
    key here is disposable: see docs/deploy.md).  A Redis that fails or does not
    answer within ``redis_timeout_s`` counts ``redis_errors`` and reads as a miss;
    it is then left alone for :attr:`RedisStore.retry_s`, so an outage costs a
    request at most one timeout and never fails it (:class:`RedisStore`).
Integrity
    Every stored blob carries a blake2b digest of its body.  A blob whose digest,
    magic or length does not match (a truncated file, flipped bits, an older
    format) is logged, dropped and reported as a miss, so the caller recomputes;
    it never raises and never returns a wrong value.
Serialization
    numpy arrays go into an ``.npz`` archive loaded with ``allow_pickle=False``;
    everything else (dicts, lists, tuples, scalars, bytes, frozen dataclasses)
    is described by a JSON document referring to those arrays.  Unlike pickle,
    loading a blob never runs code, so a cache directory shared between users or
    machines cannot be turned into code execution.  Dataclasses are rebuilt only
    from modules listed in ``trusted_modules`` (default: ``a2pm``).
Values handed out
    A hit and a miss of :meth:`Cache.get_or_compute` both return the value as
    decoded from its blob, with its numpy arrays read-only: the memory tier
    shares one object between callers, and a caller mutating it by accident
    would otherwise change what later callers get.  Copy before modifying.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import io
import json
import logging
import os
import sqlite3
import struct
import threading
import time
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import diskcache
import numpy as np

from .errors import ConfigError, InputError

__all__ = [
    "Cache",
    "NullCache",
    "content_key",
    "default_cache_dir",
    "encode_value",
    "decode_value",
    "CorruptEntry",
    "RedisStore",
]

logger = logging.getLogger(__name__)

_MAGIC = b"A2PMC\x01"  # format name and version; another version reads as corrupt
_DIGEST_SIZE = 32
_HEADER = struct.Struct("<Q")  # length of the JSON document
_LEASE_PREFIX = "lease:"
_MISSING = object()


class CorruptEntry(ValueError):
    """A stored blob failed its integrity check (raised by :func:`decode_value`)."""


# ----------------------------------------------------------------------------- keys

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


# ---------------------------------------------------------------------- serialization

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


# ---------------------------------------------------------------------------- caches

class _BytesOnlyDisk(diskcache.Disk):
    """diskcache's Disk that never unpickles: our values are bytes, our keys strings.

    A row written by someone else in diskcache's pickle mode reads as empty
    bytes (so: a corrupt entry, dropped), and a pickled key reads as None.
    """

    def get(self, key, raw):
        return super().get(key, raw) if raw else None

    def fetch(self, mode, filename, value, read):
        if mode == diskcache.core.MODE_PICKLE:
            return b""
        return super().fetch(mode, filename, value, read)


_STAT_NAMES = ("memory_hits", "memory_misses", "disk_hits", "disk_misses", "sets",
               "corrupt", "errors", "computes", "waits", "redis_hits", "redis_misses",
               "redis_errors")


class RedisStore:
    """Blobs in a Redis shared by every process and node: ``get`` / ``set`` with a TTL,
    ``delete``, and leases (``add``: SET NX EX; ``release``: delete if still ours).

    Never raises for Redis: an operation that fails (refused, reset, no answer within
    ``timeout_s``; redis-py's own retries are off) is logged, passed to ``on_error`` and
    answers as a miss (``None`` from :meth:`get`, ``None`` from :meth:`add`).  After a
    failure Redis is skipped for ``retry_s`` seconds (every operation answers "failed" at
    once), so an outage costs at most one timeout per ``retry_s``; then it is tried again.
    """

    def __init__(self, url: str, *, prefix: str = "a2pm:cache:",
                 ttl_s: float = 7 * 86400,  # choice: a collection is matched over days
                 timeout_s: float = 0.5,  # choice: a LAN round trip is < 1 ms; a blob a few ms
                 retry_s: float = 5.0, on_error: Callable[[], None] | None = None):
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry
        if not isinstance(url, str) or not url.startswith(("redis://", "rediss://", "unix://")):
            raise ConfigError(f"redis_url must look like redis://host:port/db, got {url!r}",
                              field="redis_url")
        self.url, self.prefix, self.ttl_s = url, prefix, ttl_s
        self.timeout_s, self.retry_s, self.on_error = timeout_s, retry_s, on_error
        try:
            self._client = redis.Redis.from_url(
                url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
                retry=Retry(NoBackoff(), 0), health_check_interval=0)
        except ValueError as exc:
            raise ConfigError(f"redis_url {url!r}: {exc}", field="redis_url") from None
        self._errors = (redis.RedisError, OSError)
        self._down_until = 0.0
        self._release_script = self._client.register_script(
            "if redis.call('get', KEYS[1]) == ARGV[1] then "
            "return redis.call('del', KEYS[1]) else return 0 end")

    def __getstate__(self):
        return {k: getattr(self, k) for k in ("url", "prefix", "ttl_s", "timeout_s", "retry_s")}

    def __setstate__(self, state):
        self.__init__(state.pop("url"), **state)

    @property
    def up(self) -> bool:
        """False while skipped after a failure."""
        return time.monotonic() >= self._down_until

    def _call(self, what: str, fn, *args, **kwargs):
        if not self.up:
            return _MISSING
        try:
            return fn(*args, **kwargs)
        except self._errors as exc:
            self._down_until = time.monotonic() + self.retry_s
            logger.warning("redis %s failed at %s (%s); skipping it for %.0f s", what,
                           self.url, exc, self.retry_s)
            if self.on_error is not None:
                self.on_error()
            return _MISSING

    def get(self, key: str) -> bytes | None:
        value = self._call("read", self._client.get, self.prefix + key)
        return None if value is _MISSING else value

    def set(self, key: str, blob: bytes) -> bool:
        return self._call("write", self._client.set, self.prefix + key, blob,
                          ex=max(1, int(self.ttl_s))) is True

    def delete(self, key: str) -> None:
        self._call("delete", self._client.delete, self.prefix + key)

    def add(self, key: str, token: str, ttl_s: float) -> bool | None:
        """True: taken; False: someone holds it; None: Redis did not answer."""
        got = self._call("lease", self._client.set, self.prefix + key, token, nx=True,
                         px=max(1, int(ttl_s * 1000)))
        return None if got is _MISSING else bool(got)

    def release(self, key: str, token: str) -> None:
        self._call("release", self._release_script, keys=[self.prefix + key], args=[token])

    def ping(self) -> bool:
        return self._call("ping", self._client.ping) is True

    def close(self) -> None:
        try:
            self._client.close()
        except self._errors:
            pass


class NullCache:
    """The "no cache" cache: every lookup misses, nothing is stored."""

    enabled = False

    def __init__(self):
        self._lock = threading.Lock()
        self._stats = dict.fromkeys(_STAT_NAMES, 0)

    def get(self, key: str, default: Any = None) -> Any:
        with self._lock:
            self._stats["memory_misses"] += 1
            self._stats["disk_misses"] += 1
        return default

    def set(self, key: str, value: Any) -> Any:
        return value

    def get_or_compute(self, key: str, fn: Callable[[], Any]) -> tuple[Any, bool]:
        self.get(key)
        with self._lock:
            self._stats["computes"] += 1
        return fn(), False

    def counters(self) -> dict:
        """The hit / miss / error counters of this process (cheap: no store access)."""
        with self._lock:
            return dict(self._stats)

    def stats(self) -> dict:
        with self._lock:
            out = dict(self._stats)
        out.update(disk_entries=0, disk_bytes=0, memory_entries=0, memory_bytes=0, hit_ratio=0.0)
        return out

    def check(self) -> dict:
        return {"valid": 0, "dropped": 0}

    def clear(self) -> None:
        return None

    def close(self) -> None:
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Cache(NullCache):
    """A memory LRU (``memory_items`` / ``memory_bytes``) over a diskcache store.

    ``directory`` defaults to :func:`default_cache_dir`; ``size_limit`` bounds
    the store in bytes (evicting least recently used entries, diskcache's soft
    bound: it culls a few entries per write once over the limit).
    ``lease_seconds`` bounds how long :meth:`get_or_compute` waits for another
    process that is already computing the same key (0: never wait).
    Store failures (a locked or damaged database, a full disk) are logged and
    count as misses: the cache is an optimisation, never a reason to fail.
    """

    enabled = True

    def __init__(self, directory: str | os.PathLike | None = None, *,
                 size_limit: int = 2 ** 30,  # choice: 1 GiB, diskcache's default
                 memory_items: int = 128,  # choice: a few pairs' worth of images
                 memory_bytes: int = 256 * 2 ** 20,  # choice: feature maps can be large
                 lease_seconds: float = 120.0,  # choice: longer than one segmentation
                 poll_seconds: float = 0.05,
                 disk_min_file_size: int = 2 ** 15,  # diskcache default: smaller values inline
                 timeout: float = 30.0,
                 trusted_modules: Iterable[str] = ("a2pm",),
                 redis_url: str | None = None,
                 redis_ttl_s: float | None = None,
                 redis_timeout_s: float | None = None):
        super().__init__()
        for name, value in (("size_limit", size_limit), ("memory_items", memory_items),
                            ("memory_bytes", memory_bytes), ("disk_min_file_size",
                                                             disk_min_file_size)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}",
                                  field=name)
        for name, value in (("lease_seconds", lease_seconds), ("poll_seconds", poll_seconds),
                            ("timeout", timeout)):
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a non-negative number, got {value!r}",
                                  field=name)
        self.directory = Path(directory).expanduser() if directory else default_cache_dir()
        self.size_limit = size_limit
        self.memory_items = memory_items
        self.memory_bytes = memory_bytes
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
        self.disk_min_file_size = disk_min_file_size
        self.timeout = float(timeout)
        self.trusted_modules = tuple(trusted_modules)
        self.redis_url, self.redis_ttl_s, self.redis_timeout_s = (redis_url, redis_ttl_s,
                                                                   redis_timeout_s)
        self._memory: OrderedDict[str, tuple[Any, int]] = OrderedDict()
        self._memory_used = 0
        self._store = self._open()
        self._redis = self._open_redis()

    @classmethod
    def disabled(cls) -> NullCache:
        return NullCache()

    def _open_redis(self) -> RedisStore | None:
        if not self.redis_url:
            return None
        extra = {k: v for k, v in (("ttl_s", self.redis_ttl_s),
                                   ("timeout_s", self.redis_timeout_s)) if v is not None}
        return RedisStore(self.redis_url, on_error=lambda: self._count("redis_errors"), **extra)

    def _open(self):
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            return diskcache.Cache(str(self.directory), timeout=self.timeout,
                                   disk=_BytesOnlyDisk, size_limit=self.size_limit,
                                   eviction_policy="least-recently-used",
                                   disk_min_file_size=self.disk_min_file_size)
        except (OSError, sqlite3.Error) as exc:
            raise ConfigError(f"cannot open the cache directory {self.directory}: {exc}",
                              field="cache_dir") from exc

    # -- pickling: a worker process re-opens the same store
    def __getstate__(self):
        return {k: getattr(self, k) for k in (
            "directory", "size_limit", "memory_items", "memory_bytes", "lease_seconds",
            "poll_seconds", "disk_min_file_size", "timeout", "trusted_modules", "redis_url",
            "redis_ttl_s", "redis_timeout_s")}

    def __setstate__(self, state):
        NullCache.__init__(self)
        self.__dict__.update(state)
        self._memory = OrderedDict()
        self._memory_used = 0
        self._store = self._open()
        self._redis = self._open_redis()

    # -- helpers
    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._stats[name] += n

    def _store_call(self, what: str, fn, *args, **kwargs):
        """Run a store operation; a store failure is logged and returns _MISSING."""
        try:
            return fn(*args, **kwargs)
        except (diskcache.Timeout, sqlite3.Error, OSError) as exc:
            self._count("errors")
            logger.warning("cache %s failed in %s: %s", what, self.directory, exc)
            return _MISSING

    def _remember(self, key: str, value: Any, nbytes: int) -> None:
        if self.memory_items == 0 or nbytes > self.memory_bytes:
            return
        with self._lock:
            old = self._memory.pop(key, None)
            if old is not None:
                self._memory_used -= old[1]
            self._memory[key] = (value, nbytes)
            self._memory_used += nbytes
            while self._memory and (len(self._memory) > self.memory_items
                                    or self._memory_used > self.memory_bytes):
                _, (_, n) = self._memory.popitem(last=False)
                self._memory_used -= n

    def _drop_if_corrupt(self, key: str) -> None:
        """Delete ``key`` if it still holds a bad blob (not a fresh one a peer just wrote)."""
        def drop():
            with self._store.transact(retry=True):
                blob = self._store.get(key, default=_MISSING)
                if blob is _MISSING:
                    return
                try:
                    _verified_body(blob)
                except CorruptEntry:
                    self._store.delete(key)
        self._store_call("drop", drop)

    def _decoded(self, key: str, blob: Any, where: str) -> Any:
        """The value of a stored blob, or _MISSING when it fails its check (then dropped)."""
        try:
            return decode_value(blob, self.trusted_modules)
        except CorruptEntry as exc:
            logger.warning("cache entry %s in %s is corrupt (%s); dropping it", key, where, exc)
            self._count("corrupt")
            if where == "redis":
                self._redis.delete(key)
            else:
                self._drop_if_corrupt(key)
            return _MISSING

    def _lookup(self, key: str, record: bool = True) -> Any:
        """The value or _MISSING; ``record=False`` (a poll) leaves hit/miss counters alone."""
        with self._lock:
            item = self._memory.get(key)
            if item is not None:
                self._memory.move_to_end(key)
                if record:
                    self._stats["memory_hits"] += 1
                return item[0]
            if record:
                self._stats["memory_misses"] += 1
        if self._redis is not None:
            blob = self._redis.get(key)
            value = _MISSING if blob is None else self._decoded(key, blob, "redis")
            if record:
                self._count("redis_misses" if value is _MISSING else "redis_hits")
            if value is not _MISSING:
                self._remember(key, value, len(blob))
                return value
        blob = self._store_call("read", self._store.get, key, default=_MISSING)
        value = _MISSING if blob is _MISSING else self._decoded(key, blob, str(self.directory))
        if record:
            self._count("disk_misses" if value is _MISSING else "disk_hits")
        if value is _MISSING:
            return _MISSING
        if self._redis is not None:  # Redis lost it (evicted, expired, down): share it again
            self._redis.set(key, blob)
        self._remember(key, value, len(blob))
        return value

    # -- public API
    def get(self, key: str, default: Any = None) -> Any:
        """The stored value (arrays read-only), or ``default`` on a miss."""
        value = self._lookup(key)
        return default if value is _MISSING else value

    def set(self, key: str, value: Any) -> Any:
        """Store ``value``; returns it as a later hit will (decoded, arrays read-only).

        Raises ``TypeError`` for a value that cannot be serialized.
        """
        blob = encode_value(value)
        stored = decode_value(blob, self.trusted_modules)
        self._count("sets")
        self._store_call("write", self._store.set, key, blob, retry=True)
        if self._redis is not None:
            self._redis.set(key, blob)
        self._remember(key, stored, len(blob))
        return stored

    def __contains__(self, key: str) -> bool:
        with self._lock:
            if key in self._memory:
                return True
        found = self._store_call("read", self._store.__contains__, key)
        return found is True

    def _acquire(self, key: str, token: str) -> bool:
        if self.lease_seconds <= 0:
            return True
        if self._redis is not None:  # one lease for every node; the disk's if Redis is down
            shared = self._redis.add(_LEASE_PREFIX + key, token, self.lease_seconds)
            if shared is not None:
                return shared
        got = self._store_call("lease", self._store.add, _LEASE_PREFIX + key, token,
                               expire=self.lease_seconds, retry=True)
        return got is not False  # a broken store must not make everyone wait

    def _release(self, key: str, token: str) -> None:
        if self.lease_seconds <= 0:
            return
        if self._redis is not None:
            self._redis.release(_LEASE_PREFIX + key, token)

        def release():
            with self._store.transact(retry=True):
                if self._store.get(_LEASE_PREFIX + key) == token:
                    self._store.delete(_LEASE_PREFIX + key)
        self._store_call("release", release)

    def get_or_compute(self, key: str, fn: Callable[[], Any]) -> tuple[Any, bool]:
        """``(value, hit)``: the cached value, or ``fn()`` computed, stored and returned.

        When another process (or thread) is already computing ``key``, wait for
        its result (up to ``lease_seconds``) rather than compute it twice; if it
        fails or vanishes, compute here.  Exceptions from ``fn`` propagate and
        nothing is stored.
        """
        value = self._lookup(key)
        if value is not _MISSING:
            return value, True
        token = uuid.uuid4().hex
        deadline = time.monotonic() + self.lease_seconds
        waited = False
        while not self._acquire(key, token):
            if not waited:
                self._count("waits")
                waited = True
            time.sleep(max(self.poll_seconds, 0.001))
            value = self._lookup(key, record=False)
            if value is not _MISSING:
                return value, True
            if time.monotonic() > deadline:
                logger.warning("waited %.0f s for another worker to compute %s; computing here",
                               self.lease_seconds, key)
                token = None
                break
        try:
            if waited:  # the peer may have finished between our last poll and the lease
                value = self._lookup(key, record=False)
                if value is not _MISSING:
                    return value, True
            self._count("computes")
            return self.set(key, fn()), False
        finally:
            if token is not None:
                self._release(key, token)

    def stats(self) -> dict:
        """Counters of this process (hits and misses per tier, sets, corrupt entries, ...).

        ``hit_ratio`` = (memory hits + disk hits) / lookups; ``disk_entries`` and
        ``disk_bytes`` describe the shared store (all processes).
        """
        with self._lock:
            out = dict(self._stats)
            out["memory_entries"] = len(self._memory)
            out["memory_bytes"] = self._memory_used
        lookups = out["memory_hits"] + out["memory_misses"]
        out["hit_ratio"] = (out["memory_hits"] + out["disk_hits"]) / lookups if lookups else 0.0
        entries = self._store_call("stats", len, self._store)
        volume = self._store_call("stats", self._store.volume)
        out["disk_entries"] = 0 if entries is _MISSING else entries
        out["disk_bytes"] = 0 if volume is _MISSING else volume
        return out

    def check(self) -> dict:
        """Verify every stored blob; drop the bad ones. Returns ``{"valid", "dropped"}``."""
        valid = dropped = 0
        keys = self._store_call("scan", lambda: list(self._store.iterkeys()))
        for key in ([] if keys is _MISSING else keys):
            if isinstance(key, str) and key.startswith(_LEASE_PREFIX):
                continue
            blob = self._store_call("read", self._store.get, key, default=_MISSING)
            if blob is _MISSING:
                continue
            try:
                _verified_body(blob)
                valid += 1
            except CorruptEntry:
                dropped += 1
                self._count("corrupt")
                self._drop_if_corrupt(key)
                with self._lock:
                    item = self._memory.pop(key, None)
                    if item is not None:
                        self._memory_used -= item[1]
        return {"valid": valid, "dropped": dropped}

    def clear(self) -> None:
        """Remove every entry from memory and disk (counters are kept)."""
        with self._lock:
            self._memory.clear()
            self._memory_used = 0
        self._store_call("clear", self._store.clear, retry=True)

    def close(self) -> None:
        self._store_call("close", self._store.close)
        if self._redis is not None:
            self._redis.close()
