"""The caches: :class:`NullCache` and :class:`Cache`, a memory LRU over the stores.

:class:`Cache` looks a key up in memory, then (with a ``redis_url``) Redis, then
the disk store.  A blob is written to Redis beside the disk, a disk hit that
Redis missed is copied up, and the lease of :meth:`Cache.get_or_compute` is
taken in Redis (``SET NX EX``; the disk's when Redis does not answer), so that
no two processes or machines sharing the Redis compute the same key twice.  A
blob that fails its check (:mod:`.codec`) is logged, dropped and reported as a
miss, so the caller recomputes.

Values handed out
    A hit and a miss of :meth:`Cache.get_or_compute` both return the value as
    decoded from its blob, with its numpy arrays read-only: the memory tier
    shares one object between callers, and a caller mutating it by accident
    would otherwise change what later callers get.  Copy before modifying.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
import time
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterable

import diskcache
import numpy as np

from ..errors import ConfigError
from .codec import CorruptEntry, _verified_body, decode_value, encode_value
from .keys import default_cache_dir
from .stores import _MISSING, RedisStore, _BytesOnlyDisk

__all__ = ["Cache", "NullCache"]

logger = logging.getLogger(__name__)

_LEASE_PREFIX = "lease:"
_STAT_NAMES = ("memory_hits", "memory_misses", "disk_hits", "disk_misses", "sets",
               "corrupt", "errors", "computes", "waits", "redis_hits", "redis_misses",
               "redis_errors", "dead_leases")


def _machine() -> str:
    """This machine and pid namespace: a lease token names its holder by it and its pid,
    so that a waiter on the same machine can tell a dead holder at once."""
    import socket
    try:
        ns = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        ns = 0
    return f"{socket.gethostname()}/{ns}"


_MACHINE = _machine()


def _holder_dead(token) -> bool:
    """Whether a lease ``token`` (``machine:pid:random``) names a process of this machine
    that no longer runs (a holder elsewhere, or an older token's form: never judged dead)."""
    if isinstance(token, bytes):
        token = token.decode("utf-8", "replace")
    if not isinstance(token, str):
        return False
    machine, _, rest = token.rpartition(":")[0].rpartition(":")
    pid = rest
    if machine != _MACHINE or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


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
    process that is already computing the same key (0: never wait, no lease).  The
    lease itself expires after ``lease_ttl_seconds`` unless renewed: a heartbeat thread
    renews the leases this process holds every third of that while their computation
    runs, so a process that dies while computing (killed, out of memory) frees its key
    within ``lease_ttl_seconds`` and a waiter then computes it.
    Store failures (a locked or damaged database, a full disk) are logged and
    count as misses: the cache is an optimisation, never a reason to fail.
    """

    enabled = True

    def __init__(self, directory: str | os.PathLike | None = None, *,
                 size_limit: int = 2 ** 30,  # choice: 1 GiB, diskcache's default
                 memory_items: int = 128,  # choice: a few pairs' worth of images
                 memory_bytes: int = 256 * 2 ** 20,  # choice: feature maps can be large
                 lease_seconds: float = 120.0,  # choice: longer than one segmentation
                 lease_ttl_seconds: float = 3.0,  # choice: a dead holder stalls others <= 3 s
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
                            ("timeout", timeout), ("lease_ttl_seconds", lease_ttl_seconds)):
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a non-negative number, got {value!r}",
                                  field=name)
        self.directory = Path(directory).expanduser() if directory else default_cache_dir()
        self.size_limit = size_limit
        self.memory_items = memory_items
        self.memory_bytes = memory_bytes
        self.lease_seconds = float(lease_seconds)
        self.lease_ttl_seconds = float(lease_ttl_seconds) or 0.001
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
        self._held: dict[str, str] = {}
        self._beating: threading.Thread | None = None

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
            "lease_ttl_seconds", "poll_seconds", "disk_min_file_size", "timeout", "trusted_modules", "redis_url",
            "redis_ttl_s", "redis_timeout_s")}

    def __setstate__(self, state):
        NullCache.__init__(self)
        self.__dict__.update(state)
        self._memory = OrderedDict()
        self._memory_used = 0
        self._store = self._open()
        self._redis = self._open_redis()
        self._held = {}
        self._beating = None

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
            shared = self._redis.add(_LEASE_PREFIX + key, token, self.lease_ttl_seconds)
            if shared is not None:
                return self._hold(key, token) if shared else False
        got = self._store_call("lease", self._store.add, _LEASE_PREFIX + key, token,
                               expire=self.lease_ttl_seconds, retry=True)
        if got is False:
            return False
        return self._hold(key, token)  # a broken store must not make everyone wait

    def _hold(self, key: str, token: str) -> bool:
        """Renew the lease on ``key`` from now on (until :meth:`_release`)."""
        with self._lock:
            self._held[key] = token
            if self._beating is None or not self._beating.is_alive():
                self._beating = threading.Thread(target=self._heartbeat, daemon=True,
                                                 name="a2pm-cache-lease")
                self._beating.start()
        return True

    def _heartbeat(self) -> None:
        """Every third of ``lease_ttl_seconds``: each lease held is renewed; ends when none is."""
        while True:
            time.sleep(self.lease_ttl_seconds / 3)
            with self._lock:
                held = dict(self._held)
                if not held:
                    self._beating = None
                    return
            for key, token in held.items():
                self._renew(key, token)

    def _renew(self, key: str, token: str) -> None:
        if self._redis is not None:
            self._redis.renew(_LEASE_PREFIX + key, token, self.lease_ttl_seconds)

        def renew():
            with self._store.transact(retry=True):
                if self._store.get(_LEASE_PREFIX + key) == token:
                    self._store.touch(_LEASE_PREFIX + key, expire=self.lease_ttl_seconds)
        self._store_call("renew", renew)

    def _release(self, key: str, token: str) -> None:
        if self.lease_seconds <= 0:
            return
        with self._lock:
            if self._held.get(key) == token:
                del self._held[key]
        if self._redis is not None:
            self._redis.release(_LEASE_PREFIX + key, token)

        def release():
            with self._store.transact(retry=True):
                if self._store.get(_LEASE_PREFIX + key) == token:
                    self._store.delete(_LEASE_PREFIX + key)
        self._store_call("release", release)

    def _free_if_dead(self, key: str) -> bool:
        """Drop the lease on ``key`` when its holder is a dead process of this machine (the
        lease would keep waiters waiting until it expires); True when dropped."""
        lease = _LEASE_PREFIX + key
        if self._redis is not None:
            holder = self._redis.get(lease)
            if holder is not None and _holder_dead(holder):
                self._redis.release(lease, holder.decode("utf-8", "replace"))
                self._count("dead_leases")
                return True

        def drop():
            with self._store.transact(retry=True):
                holder = self._store.get(lease)
                if holder is not None and _holder_dead(holder):
                    self._store.delete(lease)
                    return True
            return False
        dropped = self._store_call("lease", drop) is True
        if dropped:
            self._count("dead_leases")
        return dropped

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
        token = f"{_MACHINE}:{os.getpid()}:{uuid.uuid4().hex}"
        deadline = time.monotonic() + self.lease_seconds
        waited = False
        while not self._acquire(key, token):
            if not waited:
                self._count("waits")
                waited = True
            if self._free_if_dead(key):
                continue  # its holder died (killed, crashed): take the lease now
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
