"""Never-seen pairs on a real pool of 2 (service.prepare_split): each image prepared on its
own worker at once (proven by the workers' pids and the overlap of the two jobs' wall-clock
spans; on two Ray replicas too), an area match with both workers idle on both's threads (the
pool lends a core), the same answer as one worker doing everything
(A2PM_PREPARE_SPLIT=0), and a worker killed while it prepares one image: 502 for that
request alone, the other image's products kept, the worker replaced."""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from service_helpers import CHEAP, all_ready, engines_fixture, png, start_server, texture

# DMESA's products (segmentation, dense map) are what a prepare job computes; SIFT keeps the
# match itself cheap; the warm-up skips the segmenter (it loads on the first request)
ENV = {**CHEAP, "A2PM_AREA": "dmesa"}
server = engines_fixture(workers=2, env=ENV)


def pool_only(server):
    if server.engine != "embedded":
        pytest.skip("the embedded pool's own processes")


def pair(seed: int) -> dict:
    """Two never-seen 320 x 240 images (their own seeds: nothing cached)."""
    return {"image0": ("a.png", png(texture(seed=seed))),
            "image1": ("b.png", png(texture(seed=seed + 1)))}


def workers(url: str) -> list[dict]:
    return httpx.get(url + "/v1/info", timeout=30).json()["workers"]


def match(url: str, files: dict, timeout: float = 600) -> httpx.Response:
    return httpx.post(url + "/v1/match", files=files, timeout=timeout)


def test_a_never_seen_pair_is_prepared_on_both_workers_at_once(server):
    all_ready(server.url)
    r = match(server.url, pair(11))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["prepare"] == "split"
    prep = {j["job"]: j for j in body["jobs"] if j["job"].startswith("prepare")}
    assert set(prep) == {"prepare0", "prepare1"} and body["jobs"][-1]["job"] == "match"
    pids = {prep["prepare0"]["worker_pid"], prep["prepare1"]["worker_pid"]}
    assert len(pids) == 2 and pids == {w["pid"] for w in workers(server.url)}
    # both ran at once: each started before the other ended (wall clock of the workers)
    assert max(j["started"] for j in prep.values()) < min(j["ended"] for j in prep.values())
    assert all(j["cache_hits"]["segmentation"] is False for j in prep.values())
    assert all(j["stages"]["segmentation"] > 0 for j in prep.values())
    # per image, whether it was cached before this request: the prepare jobs computed them
    assert body["cache_hits"] == {"segmentation0": False, "segmentation1": False,
                                  "features0": False, "features1": False}
    assert body["timings"]["prepare"] > 0
    # the match job then runs on one worker with both's threads (the pool lends the idle
    # worker's core; a Ray replica's CPUs are its own)
    lent = 2 * workers(server.url)[0]["threads"] if server.engine == "embedded" else None
    assert body["jobs"][-1]["threads"] == lent
    again = match(server.url, pair(11)).json()  # known now: the match job alone
    assert again["prepare"] == "seen" and [j["job"] for j in again["jobs"]] == ["match"]
    assert again["jobs"][0]["threads"] == lent  # both workers idle again: the core lent too
    assert again["matches"]["points0"] == body["matches"]["points0"]
    metrics = httpx.get(server.url + "/metrics", timeout=30).text
    assert 'a2pm_prepare_split_total{decision="split"}' in metrics
    assert 'a2pm_job_seconds_count{job="prepare",worker="0"}' in metrics


def test_the_answer_equals_that_of_one_worker_doing_everything(server, tmp_path_factory):
    pool_only(server)
    all_ready(server.url)
    split = match(server.url, pair(31)).json()
    assert split["prepare"] == "split"
    single_server = start_server(tmp_path_factory, workers=2,
                                 env={**ENV, "A2PM_PREPARE_SPLIT": "0"})
    try:
        single = match(single_server.url, pair(31)).json()
    finally:
        single_server.stop()
    assert single["prepare"] == "off" and [j["job"] for j in single["jobs"]] == ["match"]
    assert single["cache_hits"] == {"segmentation0": False, "segmentation1": False,
                                  "features0": False, "features1": False}
    for key in ("matches", "areas", "n_area_pairs", "fallback_used", "pose"):
        assert split[key] == single[key], key
    assert split["matches"]["count"] > 0


def test_a_worker_killed_while_preparing_fails_its_request_alone(server):
    pool_only(server)
    before = {w["pid"] for w in workers(server.url)}
    results = {}

    def post(name, files, options=None):
        results[name] = httpx.post(server.url + "/v1/match", files=files, timeout=600,
                                   data={"options": options} if options else None)
    victim = threading.Thread(target=post, args=("victim", pair(21)))
    victim.start()
    end = time.monotonic() + 120
    busy = []
    while len(busy) < 2 and time.monotonic() < end:
        busy = [w["pid"] for w in workers(server.url) if w["busy"]]
        time.sleep(0.02)
    assert len(busy) == 2, "the two prepare jobs never ran"
    # another request meanwhile: it waits for a worker and must not fail
    other = threading.Thread(target=post, args=("other", pair(41), '{"area": "none"}'))
    other.start()
    os.kill(busy[0], signal.SIGKILL)
    victim.join(600)
    other.join(600)
    assert results["victim"].status_code == 502, results["victim"].text
    assert results["victim"].json()["error"]["code"] == "worker_died"
    assert results["other"].status_code == 200, results["other"].text
    end = time.monotonic() + 300
    while time.monotonic() < end:
        now = workers(server.url)
        if all(w["ready"] for w in now) and busy[0] not in {w["pid"] for w in now}:
            break
        time.sleep(0.2)
    now = {w["pid"] for w in workers(server.url)}
    assert busy[0] not in now and len(now - before) == 1
    # the survivor's image is cached; the killed one's is computed again (its lease, held by
    # the dead worker, expires within Cache.lease_ttl_seconds)
    hits = []
    for name, (_, data) in pair(21).items():
        r = httpx.post(server.url + "/v1/images", files={"image": ("x.png", data)}, timeout=600)
        assert r.status_code == 200, r.text
        hits.append(r.json()["cache_hits"]["segmentation"])
    assert sorted(hits) == [False, True]
    again = match(server.url, pair(21))
    assert again.status_code == 200 and again.json()["prepare"] == "seen"


@pytest.mark.parametrize("options", ['{"area": "none"}'])
def test_plain_pairs_are_not_split(server, options):
    r = httpx.post(server.url + "/v1/match", files=pair(51), data={"options": options},
                   timeout=600)
    assert r.status_code == 200 and r.json()["prepare"] == "plain"
    assert r.json()["jobs"][0]["threads"] is None  # one whole-image match: nothing to lend
    assert np.asarray(r.json()["matches"]["points0"]).shape[1:] == (2,)
