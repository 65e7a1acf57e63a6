"""A content-addressed cache: an in-memory LRU in front of an on-disk store.

Used for segmentations now and for feature maps later.  An entry's key is a
content hash of the input (image pixels or bytes) together with the producer's
name, settings and model version (:func:`content_key`), so a hit is only ever
the answer to the very same question.

Storage
    The disk tier is a :class:`diskcache.Cache`: atomic for readers, safe for
    several processes and threads, evicting least recently used entries past
    ``size_limit`` (:mod:`.stores`).
Shared tier (``redis_url``)
    With a Redis URL the lookup order is memory, Redis, disk, and the compute
    lease is taken in Redis, so no two processes or machines sharing it compute
    the same key twice (:mod:`.cache`); a Redis that fails or is slow reads as a
    miss and never fails a request (:class:`RedisStore`).
Integrity
    Every stored blob carries a blake2b digest of its body; a blob that fails
    its check is logged, dropped and reported as a miss, so the caller
    recomputes; it never raises and never returns a wrong value (:mod:`.codec`).
Serialization
    numpy arrays in an ``.npz`` loaded with ``allow_pickle=False``, the rest in
    a JSON document: loading a blob never runs code, and dataclasses are rebuilt
    only from ``trusted_modules`` (default: ``a2pm``) (:mod:`.codec`).
Values handed out
    Hits and misses of :meth:`Cache.get_or_compute` return the value as decoded
    from its blob, numpy arrays read-only, one object shared between callers:
    copy before modifying (:mod:`.cache`).

Modules: :mod:`.keys` (content keys, the default directory), :mod:`.codec`
(blobs), :mod:`.stores` (the byte-only disk format, Redis), :mod:`.cache` (the
memory LRU, tiers and lease).
"""

from __future__ import annotations

from .cache import Cache, NullCache
from .codec import CorruptEntry, decode_value, encode_value
from .keys import content_key, default_cache_dir
from .stores import RedisStore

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
