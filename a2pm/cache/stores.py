"""The stores under the memory tier: a byte-only diskcache Disk, and the Redis tier.

Storage
    The disk tier is a :class:`diskcache.Cache` (SQLite index plus one file per
    large value), opened with :class:`_BytesOnlyDisk`.  diskcache writes a value
    to a fresh file and only then commits the index row in a transaction, so
    readers see the old entry or the new one, never half of one; it is safe for
    several processes and threads at once, and it evicts (least recently used)
    when the store grows past ``size_limit``.
Shared tier (``redis_url``)
    :class:`RedisStore` holds the blobs (the same self-checking format, verified
    the same way) with a TTL (``redis_ttl_s``) and takes leases with
    ``SET NX EX``.  Redis is bounded by its own ``maxmemory`` with
    ``allkeys-lru`` (every key here is disposable: see docs/deploy.md).  A Redis
    that fails or does not answer within ``redis_timeout_s`` counts
    ``redis_errors`` and reads as a miss; it is then left alone for
    :attr:`RedisStore.retry_s`, so an outage costs a request at most one timeout
    and never fails it.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import diskcache

from ..errors import ConfigError

__all__ = ["RedisStore"]

logger = logging.getLogger(__name__)

_MISSING = object()  # "no value" where None could be one (also used by the cache)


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


class RedisStore:
    """Blobs in a Redis shared by every process and node: ``get`` / ``set`` with a TTL,
    ``delete``, and leases (``add``: SET NX PX; ``renew``: PEXPIRE if still ours; ``release``:
    delete if still ours).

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
        self._renew_script = self._client.register_script(
            "if redis.call('get', KEYS[1]) == ARGV[1] then "
            "return redis.call('pexpire', KEYS[1], ARGV[2]) else return 0 end")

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

    def renew(self, key: str, token: str, ttl_s: float) -> None:
        """The lease's expiry set to ``ttl_s`` from now, if it is still ``token``'s."""
        self._call("renew", self._renew_script, keys=[self.prefix + key],
                   args=[token, max(1, int(ttl_s * 1000))])

    def ping(self) -> bool:
        return self._call("ping", self._client.ping) is True

    def close(self) -> None:
        try:
            self._client.close()
        except self._errors:
            pass
