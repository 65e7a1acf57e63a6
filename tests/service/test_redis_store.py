"""The Redis tier of the per-image cache (a2pm.cache) and the shared image store
(service.images) on a real redis-server: shared between processes' caches, checked like the
disk tier, bounded by a TTL, and a Redis that is gone costs a miss, never an error."""

from __future__ import annotations

import time

import numpy as np
import pytest

from a2pm.cache import Cache, encode_value
from service.images import SharedImageStore, image_id
from service.launch import free_port


@pytest.fixture
def caches(tmp_path, redis_server):
    made = []

    def make(name: str, url: str = redis_server.url, **kw) -> Cache:
        c = Cache(tmp_path / name, redis_url=url, **kw)
        made.append(c)
        return c
    yield make
    for c in made:
        c.close()


def test_a_product_computed_by_one_cache_is_found_by_another(caches, redis_server):
    a, b = caches("a", redis_ttl_s=600), caches("b")
    value = {"boxes": np.arange(12, dtype=np.float32).reshape(3, 4)}
    key = "k-shared-%d" % time.monotonic_ns()
    got, hit = a.get_or_compute(key, lambda: value)
    assert not hit
    found, hit = b.get_or_compute(key, lambda: pytest.fail("computed twice"))
    assert hit and np.array_equal(found["boxes"], value["boxes"])
    assert b.counters()["redis_hits"] == 1 and b.counters()["disk_hits"] == 0
    assert 0 < redis_server.client().ttl(f"a2pm:cache:{key}") <= 600


def test_a_corrupt_redis_blob_is_dropped_and_recomputed(caches, redis_server):
    c = caches("c")
    key = "k-corrupt-%d" % time.monotonic_ns()
    blob = bytearray(encode_value([1, 2, 3]))
    blob[-1] ^= 0xFF
    redis_server.client().set(f"a2pm:cache:{key}", bytes(blob))
    value, hit = c.get_or_compute(key, lambda: [4, 5])
    assert not hit and value == [4, 5] and c.counters()["corrupt"] == 1
    assert Cache(c.directory.parent / "d", redis_url=redis_server.url).get(key) == [4, 5]


def test_a_redis_that_is_gone_costs_a_miss_not_an_error(caches):
    c = caches("gone", url=f"redis://127.0.0.1:{free_port()}/0", redis_timeout_s=0.5)
    t0 = time.monotonic()
    value, hit = c.get_or_compute("k-gone", lambda: "computed")
    assert (value, hit) == ("computed", False)
    assert c.counters()["redis_errors"] == 1  # then skipped for retry_s: no second wait
    assert c.get("k-gone") == "computed"      # the disk tier still answers
    assert time.monotonic() - t0 < 2.0


def test_uploaded_images_are_shared_and_checked(redis_server):
    one = SharedImageStore(2 ** 20, redis_server.url, ttl_s=60, timeout_s=0.5)
    two = SharedImageStore(2 ** 20, redis_server.url, ttl_s=60, timeout_s=0.5)
    image = np.random.default_rng(1).integers(0, 255, (40, 50, 3), dtype=np.uint8)
    key = one.put(image)
    assert key == image_id(image) and np.array_equal(two.get(key), image)
    other = np.zeros((4, 4), np.uint8)  # a blob under an id it does not have: never answered
    redis_server.client().set("a2pm:image:" + "0" * 64, encode_value(other))
    assert two.get("0" * 64) is None and not redis_server.client().exists("a2pm:image:" + "0" * 64)


def test_a_redis_that_does_not_answer_costs_one_timeout(caches):
    """A listener that accepts and never answers (a hung Redis): bounded by the timeout."""
    import socket
    with socket.socket() as mute:
        mute.bind(("127.0.0.1", 0))
        mute.listen(8)
        c = caches("mute", url=f"redis://127.0.0.1:{mute.getsockname()[1]}/0",
                   redis_timeout_s=0.3)
        t0 = time.monotonic()
        for i in range(3):  # the first waits its timeout, the others skip Redis at once
            assert c.get_or_compute(f"k-mute-{i}", lambda: i) == (i, False)
        assert time.monotonic() - t0 < 1.5
        assert c.counters()["redis_errors"] == 1


def test_the_redis_lease_is_renewed_while_its_holder_computes(caches, redis_server):
    import threading
    # two caches on their own disks: only the Redis lease keeps b from computing too
    a, b = caches("a", lease_ttl_seconds=0.3), caches("b", lease_ttl_seconds=0.3)
    key = "k-lease-%d" % time.monotonic_ns()
    started = threading.Event()

    def slow():
        started.set()
        time.sleep(2.0)  # ~7 ttls: only the heartbeat keeps the lease
        return {"who": np.array([1])}
    holder = threading.Thread(target=a.get_or_compute, args=(key, slow))
    holder.start()
    started.wait(10)
    time.sleep(1.0)
    assert redis_server.client().pttl(f"a2pm:cache:lease:{key}") > 0  # renewed, not expired
    value, hit = b.get_or_compute(key, lambda: {"who": np.array([2])})
    holder.join(10)
    assert hit and value["who"][0] == 1
