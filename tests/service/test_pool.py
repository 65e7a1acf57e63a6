"""The engines under load: parallel requests, 503 when full, deadlines (both engines); a killed
worker and draining (the embedded pool; a Ray replica killed: test_shared.py)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import pytest

from service_helpers import CHEAP, all_ready, engines_fixture, png, texture

SLOW = json.dumps({"size": 960, "max_keypoints": 8000})  # sift at 960 px: a few tenths of a second

server = engines_fixture(workers=2, env={**CHEAP, "A2PM_QUEUE_SIZE": "2"})


def pool_only(server):
    if server.engine != "embedded":
        pytest.skip("the embedded pool's own processes (Ray's replica kill: test_shared.py)")


@pytest.fixture(scope="module")
def files(synthetic_pair):
    a, b, _ = synthetic_pair
    return {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}


def new_big_files(seed: int) -> dict:
    """A large pair of its own: the service caches a pair's matches, so a request meant to
    keep a worker busy must bring images it has not seen."""
    a = texture(720, 960, seed=seed)
    b = cv2.warpAffine(a, cv2.getRotationMatrix2D((480, 360), 3.0, 1.0), (960, 720))
    return {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}


@pytest.fixture(scope="module")
def big_files():
    return new_big_files(3)


def workers(server) -> list[dict]:
    return httpx.get(server.url + "/v1/info", timeout=30).json()["workers"]


def test_eight_parallel_requests_all_answered_the_refused_with_retry_after(server):
    # one burst proves both: capacity 2 + queue 2 serve at least 2, the rest are refused
    # with 503 overloaded and a Retry-After
    bursts = [new_big_files(200 + i) for i in range(8)]  # none answered from the cache

    def one(i):
        return httpx.post(server.url + "/v1/match", files=bursts[i], data={"options": SLOW},
                          timeout=120)
    t0 = time.monotonic()
    with ThreadPoolExecutor(8) as ex:
        answers = list(ex.map(one, range(8)))
    codes = [r.status_code for r in answers]
    assert all(c in (200, 503) for c in codes), codes
    assert codes.count(200) >= 2  # both workers served (capacity 2 + queue 2)
    assert time.monotonic() - t0 < 100
    refused = [r for r in answers if r.status_code == 503]
    assert refused and all(r.headers.get("Retry-After") for r in refused)
    assert all(r.json()["error"]["code"] == "overloaded" for r in refused)


def test_deadline_is_504(server, big_files):
    r = httpx.post(server.url + "/v1/match", files=big_files,
                   data={"options": json.dumps({"size": 960, "max_keypoints": 8000,
                                                "timeout_s": 0.02})}, timeout=60)
    assert r.status_code == 504 and r.json()["error"]["code"] == "deadline_exceeded"


def test_killed_worker_fails_only_its_request_and_is_replaced(server, files, big_files):
    pool_only(server)
    # wait until the worker that ran the abandoned (504) job is free again
    end = time.monotonic() + 60
    while any(w["busy"] for w in workers(server)) and time.monotonic() < end:
        time.sleep(0.1)
    before = {w["pid"] for w in workers(server)}
    results = {}

    def slow(name):
        results[name] = httpx.post(server.url + "/v1/match",
                                   files=new_big_files(101 if name == "victim" else 102),
                                   data={"options": SLOW}, timeout=120)
    victim = threading.Thread(target=slow, args=("victim",))
    victim.start()
    end = time.monotonic() + 30
    busy = []
    while not busy and time.monotonic() < end:
        busy = [w["pid"] for w in workers(server) if w["busy"]]
        time.sleep(0.02)
    assert busy, "the slow request never reached a worker"
    other = threading.Thread(target=slow, args=("other",))  # goes to the other worker
    other.start()
    os.kill(busy[0], signal.SIGKILL)
    victim.join(120)
    other.join(120)
    assert 500 <= results["victim"].status_code < 600
    assert results["victim"].json()["error"]["code"] == "worker_died"
    assert results["other"].status_code == 200, results["other"].text
    end = time.monotonic() + 120
    while time.monotonic() < end:
        now = workers(server)
        if all(w["ready"] for w in now) and busy[0] not in {w["pid"] for w in now}:
            break
        time.sleep(0.2)
    now = {w["pid"] for w in workers(server)}
    assert busy[0] not in now and len(now - before) == 1
    for _ in range(3):
        assert httpx.post(server.url + "/v1/match", files=files, timeout=60).status_code == 200
    metrics = httpx.get(server.url + "/metrics", timeout=30).text
    assert "a2pm_worker_restarts_total 1.0" in metrics


def leases(cache_dir: Path) -> dict[str, tuple[int, float]]:
    """The cache's leases: key -> (holder's pid, expiry as a Unix instant), read from the disk
    store's index without opening it as a cache (which would rewrite its settings); a
    token is ``machine:pid:uuid``."""
    db = cache_dir / "cache.db"
    if not db.is_file():
        return {}
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
        rows = c.execute("SELECT key, value, expire_time FROM Cache "
                         "WHERE key LIKE 'lease:%'").fetchall()
    return {k: (int(v.rsplit(":", 2)[-2]), expire) for k, v, expire in rows
            if isinstance(v, str) and v.count(":") >= 2}


def test_a_worker_killed_holding_a_lease_the_next_request_starts_on_the_other_at_once(server):
    """Issue 39's target: a worker SIGKILLed mid-match while it holds a compute lease; its
    request answers 502, and a request for the same images sent right after the kill starts on
    the other worker within 1 s (the job's ``started``, taken in the worker) and takes the
    dead worker's lease over at once, long before that lease would have expired."""
    pool_only(server)
    all_ready(server.url, 2)
    end = time.monotonic() + 60
    while any(w["busy"] for w in workers(server)) and time.monotonic() < end:
        time.sleep(0.05)
    pids = {w["pid"] for w in workers(server)}
    cache_dir = Path(server.env["A2PM_CACHE_DIR"])
    pair = new_big_files(104)  # never seen: the victim computes its features under leases
    results = {}

    def post(name):
        results[name] = httpx.post(server.url + "/v1/match", files=pair,
                                   data={"options": SLOW}, timeout=120)
        results[name + "_at"] = time.time()
    victim = threading.Thread(target=post, args=("victim",))
    victim.start()
    held, end = [], time.monotonic() + 30
    while not held and time.monotonic() < end:
        held = [(k, pid, expires) for k, (pid, expires) in leases(cache_dir).items() if pid in pids]
        time.sleep(0.005)
    assert held, "the victim's worker never took a cache lease"
    key, dead, expires = held[0]
    killed_at = time.time()
    os.kill(dead, signal.SIGKILL)
    after = threading.Thread(target=post, args=("after",))
    after.start()
    taken_at = None
    while after.is_alive() and taken_at is None:
        holder = leases(cache_dir).get(key)
        if holder and holder[0] != dead:
            taken_at = time.time()
        time.sleep(0.005)
    victim.join(120)
    after.join(120)
    assert results["victim"].status_code == 502, results["victim"].text
    assert results["victim"].json()["error"]["code"] == "worker_died"
    assert results["after"].status_code == 200, results["after"].text
    job = results["after"].json()["jobs"][-1]
    assert job["worker_pid"] in pids - {dead}
    print(f"kill -> the victim's 502 {(results['victim_at'] - killed_at) * 1e3:.0f} ms, "
          f"-> next job start {(job['started'] - killed_at) * 1e3:.0f} ms, -> the dead "
          f"worker's lease taken {((taken_at or 0) - killed_at) * 1e3:.0f} ms (it would have "
          f"expired at {(expires - killed_at) * 1e3:.0f} ms), -> the job's end "
          f"{(job['ended'] - killed_at) * 1e3:.0f} ms")
    assert job["started"] - killed_at < 1.0
    assert taken_at is not None and taken_at < expires
    assert dead not in {pid for pid, _ in leases(cache_dir).values()}


def test_shutdown_drains_in_flight_requests(server):
    pool_only(server)
    results = {}

    def slow():
        results["r"] = httpx.post(server.url + "/v1/match", files=new_big_files(103),
                                  data={"options": SLOW}, timeout=120)
    t = threading.Thread(target=slow)
    t.start()
    end = time.monotonic() + 30
    while not any(w["busy"] for w in workers(server)) and time.monotonic() < end:
        time.sleep(0.02)
    pids = [w["pid"] for w in workers(server)]
    server.proc.send_signal(signal.SIGTERM)
    t.join(120)
    assert results["r"].status_code == 200, results["r"].text
    assert server.proc.wait(60) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal it got
    time.sleep(0.5)
    for pid in pids:  # the workers went with it
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
