"""Both engines with a shared Redis (a real redis-server): an image uploaded through one
worker / replica is matched through another with its products found in Redis, an upload
is matched by id on another node, a Ray replica killed mid-request fails only that
request, and a Redis stopped mid-run fails no request."""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time

import cv2
import httpx
import pytest

from service_helpers import CHEAP, H_01, all_ready, png, start_engine, start_server, texture



@pytest.fixture(scope="module", params=["embedded", "ray"])
def server(request, tmp_path_factory, redis_server):
    s = start_engine(request.param, request, tmp_path_factory, workers=2,
                     env={**CHEAP, "A2PM_REDIS_URL": redis_server.url, "A2PM_QUEUE_SIZE": "4",
                          # a slow match on a shared 2-core machine, beside a replica starting
                          "A2PM_DEADLINE_S": "400"})
    yield s
    s.stop()


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        yield c


def metric(http, name: str, **labels) -> float:
    text = http.get("/metrics").text
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))  # as exposed
    pattern = rf"^{name}" + (rf"\{{{re.escape(want)}\}}" if want else "") + r" ([0-9.e+-]+)$"
    found = re.search(pattern, text, re.M)
    return float(found.group(1)) if found else 0.0


def pair(seed: int):
    a = texture(seed=seed)
    return a, cv2.warpPerspective(a, H_01, (a.shape[1], a.shape[0]))


def test_upload_through_one_worker_match_through_another_hits_redis(http, redis_server):
    for seed in range(100, 110):  # fresh images until two different processes served them
        a, b = pair(seed)
        up = http.post("/v1/images", files={"image": ("a.png", png(a))})
        assert up.status_code == 200, up.text
        assert up.json()["cache_hits"] == {"features": False}  # computed by this upload
        before = metric(http, "a2pm_cache_tier_hits_total", tier="redis")
        r = http.post("/v1/match", data={"image0_id": up.json()["id"]},
                      files={"image1": ("b.png", png(b))})
        assert r.status_code == 200, r.text
        if r.json()["worker_pid"] != up.json()["worker_pid"]:
            break
    else:
        pytest.fail("every match ran on the process that prepared its image")
    # the other process found image 0's features in Redis (its memory had never seen them)
    assert metric(http, "a2pm_cache_tier_hits_total", tier="redis") >= before + 1
    client = redis_server.client()
    assert client.exists(f"a2pm:image:{up.json()['id']}")
    assert any(True for _ in client.scan_iter("a2pm:cache:*", count=1000))


def test_uploaded_image_is_matched_by_id_on_another_node(http, redis_server, tmp_path_factory,
                                                         synthetic_pair):
    a, b, _ = synthetic_pair
    key = http.post("/v1/images", files={"image": ("b.png", png(b))}).json()["id"]
    other = start_server(tmp_path_factory, workers=1,
                         env={**CHEAP, "A2PM_REDIS_URL": redis_server.url})
    try:
        r = httpx.post(other.url + "/v1/match", files={"image0": ("a.png", png(a))},
                       data={"image1_id": key}, timeout=60)
    finally:
        other.stop()
    assert r.status_code == 200, r.text
    assert r.json()["image1"]["id"] == key and r.json()["matches"]["count"] > 50


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def computing_replica(pids: list[int], within_s: float = 60.0) -> int | None:
    """The replica that is burning CPU now (a match runs in it), seen over 0.5 s samples."""
    end = time.monotonic() + within_s
    last = {p: cpu_seconds(p) for p in pids}
    while time.monotonic() < end:
        time.sleep(0.5)
        now = {p: cpu_seconds(p) for p in pids}
        busy = max(pids, key=lambda p: now[p] - last[p])
        # 30 % of a core: a match, not Serve's housekeeping (60 % missed it once in CI, the
        # other test process busy on both cores)
        if now[busy] - last[busy] >= 0.15:
            return busy
        last = now
    return None


def test_replica_killed_mid_request_fails_only_it(server, http):
    if server.engine != "ray":
        pytest.skip("a killed embedded worker: test_pool.py")
    # sift on 1920 x 1440 takes seconds on a replica's one thread: the kill lands inside it.
    # Each request has its own images: with the same ones the survivor would wait on the
    # killed replica's cache lease of them (Cache.lease_ttl_seconds, 3 s) before computing them
    def files(seed):
        big = texture(1440, 1920, seed=seed)
        return {"image0": ("a.png", png(big)),
                "image1": ("b.png", png(cv2.warpAffine(big, cv2.getRotationMatrix2D(
                    (960, 720), 2.0, 1.0), (1920, 1440))))}
    pids = [w["pid"] for w in all_ready(server.url) if w["ready"]]
    assert len(pids) == 2
    results = {}

    def slow(name, seed):
        results[name] = httpx.post(server.url + "/v1/match", files=files(seed),
                                   data={"options": json.dumps({"size": 1920})}, timeout=450)
    threads = [threading.Thread(target=slow, args=(n, seed)) for n, seed in (("one", 5), ("two", 6))]
    for t in threads:
        t.start()
    victim = computing_replica(pids)
    assert victim is not None, "no replica started computing the match"
    os.kill(victim, signal.SIGKILL)
    for t in threads:
        t.join(450)
    codes = sorted(r.status_code for r in results.values())
    assert codes[0] == 200 and codes[1] in (502, 503), [r.text[:200] for r in results.values()]
    failed = next(r for r in results.values() if r.status_code != 200)
    assert failed.json()["error"]["code"] in ("worker_died", "not_ready", "overloaded")
    small_a, small_b = pair(7)
    r = http.post("/v1/match", files={"image0": ("a.png", png(small_a)),
                                      "image1": ("b.png", png(small_b))})
    assert r.status_code == 200, r.text
    end = time.monotonic() + 90  # Serve starts a replacement
    while time.monotonic() < end:
        now = [w for w in http.get("/v1/info").json()["workers"] if w["ready"]]
        if len(now) == 2 and victim not in {w["pid"] for w in now}:
            break
        time.sleep(0.5)
    else:
        pytest.fail("the killed replica was not replaced")
    assert metric(http, "a2pm_worker_restarts_total") >= 1
    assert http.get("/readyz").json()["workers_ready"] == 2


def test_redis_stopped_mid_run_still_answers(http, redis_server, synthetic_pair):
    a, b, _ = synthetic_pair
    files = {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}
    before = metric(http, "a2pm_store_errors_total", store="redis", part="cache")
    redis_server.stop()
    try:
        for seed in (200, 201):  # fresh images: their products are looked up and written
            x, y = pair(seed)
            t0 = time.monotonic()
            r = http.post("/v1/match", files={"image0": ("x.png", png(x)),
                                              "image1": ("y.png", png(y))})
            assert r.status_code == 200, r.text
            assert time.monotonic() - t0 < 30
        up = http.post("/v1/images", files={"image": files["image1"]})
        assert up.status_code == 200, up.text
        r = http.post("/v1/match", files={"image0": files["image0"]},
                      data={"image1_id": up.json()["id"]})
        assert r.status_code == 200, r.text  # the uploading process kept its own copy
        assert metric(http, "a2pm_store_errors_total", store="redis", part="cache") > before
        assert metric(http, "a2pm_store_errors_total", store="redis", part="images") >= 1
    finally:
        redis_server.start()
