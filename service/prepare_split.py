"""Never-seen pairs: each image prepared on its own idle worker at once, then the match.

A match of two images whose per-image products (segmentation, area graph, DMESA's or
MESA's dense maps, the point matcher's whole-image features) are not cached spends most
of its time on them, one worker doing both images.  When the engine has two idle
workers (replicas) and neither image of the pair is known to this process, the route
runs one ``"prepare"`` job per image, on the two workers at once, through the shared
cache, and then the ``"match"`` job, which finds both images' products there.

* **What is known**: :class:`SeenImages`, an LRU of the (image, area, matcher, size,
  confs) this process has matched or prepared; a known image costs nothing.  It can be
  stale (an entry evicted from the cache since, another process's preparation): then
  the match job computes what is missing, as it always did, or a prepare job finds it
  in the cache and returns in milliseconds.
* **Under load nothing changes**: fewer than two idle workers, an image already known,
  the same image twice, ``area="none"`` (the plain products are cheap and the match
  job already extracts both images' features at once) or ``A2PM_PREPARE_SPLIT=0``:
  one match job does everything, as before.  No work is done twice: the match job
  finds the products cached, and the cache's lease makes a concurrent request for the
  same image wait for its result rather than compute it again.
* **An area match of a request alone in the service** with two workers idle (after a
  split, or of known images) runs on one
  of them with both's torch threads, the other kept out of the pool meanwhile (its core is
  lent, not shared): DMESA's area pairs and the whole-image match at once, then each crop's
  two sides (:func:`a2pm.parallel.both`).  The answer's ``jobs[-1].threads`` says so.
* **Faults**: a worker dying under one image's prepare job fails the request with 502
  ``worker_died`` (no retry: an image that kills a worker would kill a second one); the
  other image's prepare job finishes and its product stays cached; the pool replaces
  the dead worker.  Any other failure of a prepare job (e.g. an option only the match
  validates) falls back to the match job, which answers as it always did.
* **Where it ran**: each job's worker (index and pid), its wait for a worker
  (``queue``), its seconds and wall-clock span go into the answer's ``jobs`` and
  ``/metrics`` (``a2pm_job_seconds{job,worker}``, ``a2pm_job_wait_seconds{job}``,
  ``a2pm_prepare_split_total{decision}``).
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections import OrderedDict

from .errors import DeadlineExceeded, WorkerDied

__all__ = ["SeenImages", "preparation", "run_match", "job_record"]

#: the match options that change an image's cached products
_PRODUCT_OPTIONS = ("area", "matcher", "size", "matcher_conf", "area_conf", "fusion_conf")


def preparation(options: dict) -> dict:
    """The part of a match job's options that decides the per-image products."""
    return {k: options.get(k) for k in _PRODUCT_OPTIONS}


class SeenImages:
    """Images whose products this process had a worker compute (an LRU of keys)."""

    def __init__(self, max_items: int = 4096):  # choice: ~300 bytes a key, ~1 MB in all
        self.max_items = max_items
        self._keys: OrderedDict[str, None] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def key(image_id: str, options: dict) -> str:
        return image_id + json.dumps(preparation(options), sort_keys=True, default=str)

    def __contains__(self, key: str) -> bool:
        with self._lock:
            if key in self._keys:
                self._keys.move_to_end(key)
                return True
            return False

    def add(self, key: str) -> None:
        with self._lock:
            self._keys[key] = None
            self._keys.move_to_end(key)
            while len(self._keys) > self.max_items:
                self._keys.popitem(last=False)


def job_record(name: str, out: dict) -> dict:
    """One job's line of the answer's ``jobs``: where it ran, how long it waited and ran."""
    return {"job": name, "worker": out.get("worker"), "worker_pid": out.get("pid"),
            "queue": float(out.get("queue_s") or 0.0),
            "seconds": float(out.get("seconds", out.get("timings", {}).get("pipeline", 0.0))),
            "cpu": out.get("cpu_seconds"),
            "started": out.get("started"), "ended": out.get("ended"),
            "stages": {k: float(v) for k, v in out.get("timings", {}).items()},
            "cache_hits": dict(out.get("cache_hits", {})), "threads": out.get("threads")}


async def _prepare_both(engine, payload: dict, deadline: float, workers: list) -> list:
    """The two prepare jobs at once; their results (or exceptions), both waited for.  Shielded:
    a request cancelled meanwhile (the client went) still runs both, so each reserved worker
    goes back to the pool."""
    prep = preparation(payload["options"])
    jobs = [asyncio.ensure_future(engine.run("prepare", {"image": payload[f"image{i}"], **prep},
                                             deadline, admitted=True, worker=workers[i]))
            for i in (0, 1)]
    return await asyncio.shield(asyncio.gather(*jobs, return_exceptions=True))


#: the decisions whose match job may borrow an idle worker's core: an area match of a lone
#: request ("plain" gains nothing: one LightGlue pass; "off" is the unsplit baseline)
LEND = ("split", "fallback", "seen", "same")


async def _match(engine, payload: dict, deadline: float, decision: str) -> dict:
    """The match job.  For a request alone in the service, with two workers idle (after a
    split they are again), the match runs on one of them with both's torch threads (DMESA's area pairs and the whole-image match at
    once, then each crop's two sides: :func:`a2pm.parallel.both`) while the other is kept
    out of the pool, so no other job shares its core.  Under load (fewer than two idle), or
    where the engine cannot lend a core (Ray: a replica's CPUs are its own), the match runs
    on one worker as always."""
    # lent only to a request alone in the service: with others in flight two jobs on two
    # cores beat one job on two (a2pm bench service at concurrency 2 and 4 lost 12 % of its
    # throughput when any request finding two workers idle took both)
    alone = engine.admitted <= 1
    lent = engine.reserve(2) if decision in LEND and alone else None
    threads = engine.borrow_threads(len(lent)) if lent else None
    if not threads:
        if lent:
            engine.unreserve(lent)
        return await engine.run("match", payload, deadline, admitted=True)
    try:
        return await engine.run("match", {**payload, "threads": threads}, deadline,
                                admitted=True, worker=lent[0])
    finally:
        engine.unreserve(lent[1:])


async def run_match(engine, payload: dict, deadline: float, admitted: bool, seen: SeenImages,
                    ids: tuple[str, str], enabled: bool = True) -> tuple[dict, list, str]:
    """The match job's result, the jobs run (:func:`job_record`) and the decision
    (``split``, ``busy``, ``seen``, ``same``, ``plain``, ``off``, ``fallback``)."""
    options = payload["options"]
    keys = [SeenImages.key(i, options) for i in ids]
    decision, jobs, tiers = "split", [], []
    if not enabled:
        decision = "off"
    elif options.get("area") == "none":
        decision = "plain"
    elif keys[0] == keys[1]:
        decision = "same"
    elif keys[0] in seen or keys[1] in seen:
        decision = "seen"
    if not admitted:  # the jobs run on this request's one place
        refusal = engine.admit()
        if refusal is not None:
            raise refusal
    workers = engine.reserve(2) if decision == "split" else None
    if decision == "split" and workers is None:
        decision = "busy"
    try:
        if workers is not None:
            results = await _prepare_both(engine, payload, deadline, workers)
            for i, r in enumerate(results):
                if isinstance(r, dict):
                    seen.add(keys[i])
                    jobs.append(job_record(f"prepare{i}", r))
                    tiers.append(r.get("cache_tiers", {}))
            for r in results:
                if isinstance(r, (WorkerDied, DeadlineExceeded)):
                    raise r
            if not all(isinstance(r, dict) for r in results):
                decision = "fallback"
        out = await _match(engine, payload, deadline, decision)
    finally:
        if not admitted:
            engine.release()
    seen.add(keys[0])
    seen.add(keys[1])
    jobs.append(job_record("match", out))
    for more in tiers:  # the prepare jobs' cache counters too, for /metrics
        for k, v in more.items():
            out.setdefault("cache_tiers", {})[k] = out.get("cache_tiers", {}).get(k, 0) + v
    return out, jobs, decision
