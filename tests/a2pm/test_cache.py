"""The content-addressed cache: keys, round trips, LRU, eviction, corruption, processes."""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import diskcache
import numpy as np
import pytest

from a2pm.area_graph import Node
from a2pm.cache import (Cache, CorruptEntry, NullCache, content_key, decode_value,
                        default_cache_dir, encode_value)
from a2pm.errors import ConfigError, InputError


@dataclass(frozen=True)
class Segmentation:  # a frozen dataclass like the segmenter's result
    boxes: np.ndarray
    scores: np.ndarray
    producer: str


def sample_value():
    rng = np.random.default_rng(0)
    return {
        "image": rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
        "desc": rng.normal(size=(100, 64)).astype(np.float32),
        "ids": np.arange(-5, 5, dtype=np.int64),
        "mask": rng.random((7, 9)) > 0.5,
        "half": np.float16([1.5, -2.25]),
        "empty": np.zeros((0, 4)),
        "meta": {"n": 3, "ratio": 0.1 + 0.2, "name": "x", "none": None, "flag": True,
                 "pair": (1, 2.0), "list": [1, "a"], "$weird": 1, "raw": b"\x00\xff"},
        "scalar": np.float32(2.5),
        "node": Node(3, (1.0, 2.0, 3.0, 4.0), 1, "segment"),
    }


def assert_same(a, b):
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a == b
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, Segmentation):
        assert_same(a.boxes, b.boxes), assert_same(a.scores, b.scores)
        assert a.producer == b.producer
    else:
        assert a == b


# ------------------------------------------------------------------ keys

def test_content_key_hashes_bytes_shape_dtype_and_settings():
    img = np.arange(24, dtype=np.uint8).reshape(4, 6)
    k = content_key(img, "mobile_sam", {"points": 16, "iou": 0.88}, "1")
    assert len(k) == 64 and int(k, 16) >= 0
    assert content_key(img.copy(), "mobile_sam", {"iou": 0.88, "points": 16}, "1") == k
    assert content_key(img, "mobile_sam", MappingProxyType({"points": 16, "iou": 0.88}), "1") == k
    others = [
        content_key(img.reshape(6, 4), "mobile_sam", {"points": 16, "iou": 0.88}, "1"),
        content_key(img.view(np.int8), "mobile_sam", {"points": 16, "iou": 0.88}, "1"),
        content_key(img.tobytes(), "mobile_sam", {"points": 16, "iou": 0.88}, "1"),
        content_key(img, "sam_vit_h", {"points": 16, "iou": 0.88}, "1"),
        content_key(img, "mobile_sam", {"points": 32, "iou": 0.88}, "1"),
        content_key(img, "mobile_sam", {"points": 16, "iou": 0.88}, "2"),
        content_key(img, "mobile_sam", {"points": 16, "iou": 0.88, "x": None}, "1"),
    ]
    bumped = img.copy()
    bumped[0, 0] += 1
    others.append(content_key(bumped, "mobile_sam", {"points": 16, "iou": 0.88}, "1"))
    assert len({k, *others}) == len(others) + 1
    # A non-contiguous view hashes like its contiguous copy.
    big = np.arange(48, dtype=np.uint8).reshape(4, 12)
    assert content_key(big[:, ::2], "p", {}, "v") == content_key(big[:, ::2].copy(), "p", {}, "v")


def test_content_key_rejects_what_it_cannot_hash():
    with pytest.raises(ConfigError) as err:
        content_key(b"abc", "p", {"fn": object()}, "1")
    assert err.value.field == "settings"
    with pytest.raises(InputError):
        content_key("not an image", "p", {}, "1")
    with pytest.raises(InputError):
        content_key(b"abc", "", {}, "1")


def test_default_directory_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("A2PM_CACHE_DIR", str(tmp_path / "explicit"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "explicit"
    with Cache() as cache:
        assert cache.directory == tmp_path / "explicit" and cache.directory.is_dir()
    monkeypatch.delenv("A2PM_CACHE_DIR")
    assert default_cache_dir() == tmp_path / "xdg" / "a2pm"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "a2pm"


# ------------------------------------------------------------------ round trips

def test_hit_returns_exactly_what_was_stored(tmp_path):
    value = sample_value()
    with Cache(tmp_path, trusted_modules=("a2pm", __name__)) as cache:
        cache.set("k", value)
        seg = Segmentation(np.ones((2, 4), np.float32), np.array([0.5, 0.25]), "mobile_sam")
        cache.set("seg", seg)
    # A fresh instance has an empty memory tier: this is a disk hit.
    with Cache(tmp_path, trusted_modules=("a2pm", __name__)) as cache:
        got = cache.get("k")
        assert_same(value, got)
        assert cache.stats()["disk_hits"] == 1
        assert cache.get("k") is got  # then a memory hit
        assert cache.stats()["memory_hits"] == 1
        with pytest.raises(ValueError):
            got["desc"][0, 0] = 1.0  # shared values are read-only
        assert_same(seg, cache.get("seg"))
        assert cache.get("absent", default="dflt") == "dflt"


def test_values_that_cannot_be_stored_raise_type_error(tmp_path):
    with Cache(tmp_path) as cache:
        for bad in (np.array([object()]), {1: "int key"}, {"a": {1, 2}}, lambda: 0):
            with pytest.raises(TypeError):
                cache.set("bad", bad)
        assert cache.get("bad") is None


def test_untrusted_dataclass_is_a_miss_not_code(tmp_path):
    seg = Segmentation(np.zeros((1, 4)), np.zeros(1), "x")
    with Cache(tmp_path, trusted_modules=(__name__,)) as cache:
        cache.set("seg", seg)
    with Cache(tmp_path) as cache:  # trusts a2pm only
        value, hit = cache.get_or_compute("seg", lambda: {"recomputed": True})
        assert not hit and value == {"recomputed": True}
        assert cache.stats()["corrupt"] == 1


def test_get_or_compute_reports_hits(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"boxes": np.arange(8.0).reshape(2, 4)}

    with Cache(tmp_path) as cache:
        v1, hit1 = cache.get_or_compute("k", compute)
        v2, hit2 = cache.get_or_compute("k", compute)
        assert (hit1, hit2) == (False, True) and len(calls) == 1
        assert_same(v1, v2)
        assert not v1["boxes"].flags.writeable  # a miss hands out what a hit will
        s = cache.stats()
        assert s["memory_hits"] == 1 and s["memory_misses"] == 1 and s["disk_misses"] == 1
        assert s["hit_ratio"] == 0.5 and s["computes"] == 1 and s["disk_entries"] == 1


def test_failing_compute_stores_nothing_and_releases_the_lease(tmp_path):
    with Cache(tmp_path, lease_seconds=30) as cache:
        with pytest.raises(RuntimeError):
            cache.get_or_compute("k", lambda: (_ for _ in ()).throw(RuntimeError("boom")))
        assert "k" not in cache
        start = time.monotonic()
        value, hit = cache.get_or_compute("k", lambda: 7)
        assert (value, hit) == (7, False) and time.monotonic() - start < 5


def test_null_cache_never_hits(tmp_path):
    cache = Cache.disabled()
    assert isinstance(cache, NullCache) and not cache.enabled
    calls = []
    for _ in range(2):
        value, hit = cache.get_or_compute("k", lambda: calls.append(1) or 5)
        assert (value, hit) == (5, False)
    assert len(calls) == 2 and cache.get("k") is None and cache.stats()["hit_ratio"] == 0.0


# ------------------------------------------------------------------ bounds

def test_memory_lru_is_bounded(tmp_path):
    with Cache(tmp_path, memory_items=2) as cache:
        for key in "abc":
            cache.set(key, np.full(10, ord(key)))
        assert cache.stats()["memory_entries"] == 2
        cache.get("b")  # memory hit; "c" is now the least recently used
        cache.get("a")  # evicted from memory: read from disk, evicts "c"
        s = cache.stats()
        assert (s["memory_hits"], s["disk_hits"]) == (1, 1)
        cache.get("b")
        cache.get("c")
        s = cache.stats()
        assert (s["memory_hits"], s["disk_hits"]) == (2, 2)
    with Cache(tmp_path, memory_items=100, memory_bytes=3000) as cache:
        for i in range(5):
            cache.set(str(i), np.zeros(100))  # about 1 kB each
        s = cache.stats()
        assert s["memory_entries"] == 2 and s["memory_bytes"] <= 3000


def test_disk_store_evicts_at_its_size_limit(tmp_path):
    limit = 400_000
    rng = np.random.default_rng(0)
    with Cache(tmp_path, size_limit=limit, memory_items=0) as cache:
        for i in range(30):
            cache.set(f"k{i}", rng.integers(0, 256, 50_000, dtype=np.uint8))
            assert cache.stats()["disk_bytes"] <= limit + 60_000
        assert cache.get("k0") is None  # the oldest went first
        assert cache.get("k29") is not None
        assert 0 < cache.stats()["disk_entries"] < 30
        cache.clear()
        assert cache.stats()["disk_entries"] == 0 and cache.get("k29") is None


# ------------------------------------------------------------------ corruption

def test_truncated_file_is_detected_dropped_and_recomputed(tmp_path):
    value = np.random.default_rng(0).normal(size=(64, 128))  # 64 kB: stored in a file
    with Cache(tmp_path) as cache:
        cache.set("k", value)
    files = list(tmp_path.rglob("*.val"))
    assert len(files) == 1
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])
    with Cache(tmp_path) as cache:
        assert cache.get("k") is None
        assert cache.stats()["corrupt"] == 1 and "k" not in cache  # dropped
        got, hit = cache.get_or_compute("k", lambda: value)
        assert not hit and np.array_equal(got, value)
    with Cache(tmp_path) as cache:
        got, hit = cache.get_or_compute("k", lambda: pytest.fail("should be a hit"))
        assert hit and np.array_equal(got, value)


@pytest.mark.parametrize("damage", ["flip", "tamper", "truncate", "not_bytes", "empty",
                                    "old_format"])
def test_damaged_inline_value_is_never_returned(tmp_path, damage):
    value = {"boxes": np.arange(12, dtype=np.float32).reshape(3, 4), "n": 3}  # stored inline
    with Cache(tmp_path) as cache:
        cache.set("k", value)
    store = diskcache.Cache(str(tmp_path))
    blob = store["k"]
    bad = {"flip": blob[:60] + bytes([blob[60] ^ 0x10]) + blob[61:],
           "tamper": blob.replace(b'"n":3', b'"n":7'),  # still valid JSON: only the digest sees it
           "truncate": blob[:-7], "not_bytes": 12345, "empty": b"",
           "old_format": b"A2PMC\x00" + blob[6:]}[damage]
    store["k"] = bad
    store.close()
    with Cache(tmp_path) as cache:
        got, hit = cache.get_or_compute("k", lambda: value)
        assert not hit and np.array_equal(got["boxes"], value["boxes"]) and got["n"] == 3
        assert cache.stats()["corrupt"] == 1
    with Cache(tmp_path) as cache:
        assert cache.check() == {"valid": 1, "dropped": 0}


class _Planted:
    """A pickle that, if ever loaded, leaves a file behind."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "unpickled"))


def test_pickled_rows_are_never_unpickled(tmp_path):
    marker = tmp_path / "marker"
    store = tmp_path / "store"
    with Cache(store) as cache:
        cache.set("k", np.zeros(2))
    raw = diskcache.Cache(str(store))
    raw["k"] = _Planted(str(marker))  # diskcache pickles what is not bytes/str/number
    raw[("tuple", "key")] = b"pickled key"
    raw.close()
    with Cache(store) as cache:
        assert cache.get("k") is None and not marker.exists()
        assert "k" not in cache and cache.stats()["corrupt"] == 1  # dropped
        assert cache.check() == {"valid": 0, "dropped": 0}  # the pickled key is skipped
    assert not marker.exists()


def test_check_drops_bad_entries(tmp_path):
    with Cache(tmp_path) as cache:
        cache.set("good", np.zeros(3))
        cache.set("bad", np.ones(3))
        raw = diskcache.Cache(str(tmp_path))
        raw["bad"] = raw["bad"][:-1]
        raw.close()
        assert cache.check() == {"valid": 1, "dropped": 1}
        assert "bad" not in cache and np.array_equal(cache.get("good"), np.zeros(3))


def test_decode_value_checks_integrity():
    blob = encode_value([np.zeros(2), "x"])
    assert decode_value(blob)[1] == "x"
    with pytest.raises(CorruptEntry):
        decode_value(blob[:-1])
    with pytest.raises(CorruptEntry):
        decode_value(b"junk")


# ------------------------------------------------------------------ processes

def _expected(seed: int):
    return {"boxes": np.random.default_rng(seed).normal(size=(300, 4)), "seed": seed}


def _fill(cache: Cache, key: str, out: str, idx: int, barrier) -> None:
    def compute():
        (Path(out) / f"computed_{idx}").write_text("1")
        time.sleep(0.4)  # long enough for the other process to arrive meanwhile
        return _expected(42)

    barrier.wait(timeout=60)
    value, hit = cache.get_or_compute(key, compute)
    np.save(Path(out) / f"boxes_{idx}.npy", value["boxes"])
    (Path(out) / f"result_{idx}.json").write_text(json.dumps({"hit": hit, "seed": value["seed"]}))


@pytest.mark.parametrize("lease_seconds", [30.0, 0.0], ids=["lease", "no_lease"])
def test_two_processes_fill_the_same_key(tmp_path, lease_seconds):
    ctx = mp.get_context("spawn")
    store, out = tmp_path / "store", tmp_path / "out"
    out.mkdir()
    cache = Cache(store, lease_seconds=lease_seconds, poll_seconds=0.02)
    key = content_key(np.zeros((8, 8), np.uint8), "test", {"a": 1}, "1")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_fill, args=(cache, key, str(out), i, barrier)) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=90)
    assert [p.exitcode for p in procs] == [0, 0]
    want = _expected(42)["boxes"]
    results = []
    for i in range(2):
        assert np.array_equal(np.load(out / f"boxes_{i}.npy"), want)
        results.append(json.loads((out / f"result_{i}.json").read_text()))
    assert all(r["seed"] == 42 for r in results)
    computed = len(list(out.glob("computed_*")))
    if lease_seconds:  # one computes, the other waits for its result
        assert computed == 1 and sorted(r["hit"] for r in results) == [False, True]
    else:
        assert computed >= 1
    raw = diskcache.Cache(str(store))
    assert list(raw.iterkeys()) == [key]  # one entry, no lease left behind
    raw.close()
    assert cache.check() == {"valid": 1, "dropped": 0}
    assert np.array_equal(cache.get(key)["boxes"], want)
    cache.close()


# ------------------------------------------------------------------ the lease's heartbeat

def _compute_in_child(cache: Cache, key: str, out: str, seconds: float) -> None:
    def compute():
        (Path(out) / "computing").write_text("1")
        time.sleep(seconds)
        return _expected(7)
    cache.get_or_compute(key, compute)


def _wait_for_file(path: Path, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < end, f"{path} never appeared"
        time.sleep(0.02)


def _start_holder(tmp_path, seconds: float, ttl: float):
    ctx = mp.get_context("spawn")
    out = tmp_path / "out"
    out.mkdir()
    cache = Cache(tmp_path / "store", lease_seconds=120, lease_ttl_seconds=ttl, poll_seconds=0.02)
    key = content_key(np.zeros((8, 8), np.uint8), "lease", {"s": seconds}, "1")
    proc = ctx.Process(target=_compute_in_child, args=(cache, key, str(out), seconds))
    proc.start()
    _wait_for_file(out / "computing")
    return cache, key, proc


def test_a_living_holder_keeps_its_lease_past_the_ttl(tmp_path):
    # the child computes for 3 s, ten times the lease's 0.3 s: only its heartbeat keeps
    # the lease, and a waiter gets the child's value instead of computing it again
    cache, key, proc = _start_holder(tmp_path, seconds=3.0, ttl=0.3)
    value, hit = cache.get_or_compute(key, lambda: _expected(1))
    proc.join(60)
    assert proc.exitcode == 0
    assert hit and value["seed"] == 7
    cache.close()


def test_a_killed_holder_on_this_machine_frees_its_key_at_once(tmp_path):
    """The lease names its holder (machine, pid): a waiter on the same machine sees that the
    holder is gone and takes the key without waiting for the lease to expire (here 60 s)."""
    import os
    import signal
    cache, key, proc = _start_holder(tmp_path, seconds=600.0, ttl=60.0)
    assert cache._store.get("lease:" + key) is not None
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(30)
    t0 = time.monotonic()
    value, hit = cache.get_or_compute(key, lambda: _expected(1))
    waited = time.monotonic() - t0
    assert not hit and value["seed"] == 1 and cache.counters()["dead_leases"] == 1
    assert waited < 30.0, waited  # not the lease's 60 s
    # a living holder's lease is never taken: the other test above waits for its value
    cache.close()
