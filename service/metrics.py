"""Prometheus metrics of one app (its own registry, so two apps in a process do not clash).

``a2pm_requests_total{route,status}``, ``a2pm_request_seconds{route}``,
``a2pm_stage_seconds{stage}`` (pipeline stages and queue / decode), ``a2pm_queue_depth``,
``a2pm_inflight``, ``a2pm_workers_ready``, ``a2pm_worker_restarts_total``,
``a2pm_cache_lookups_total{product,result}``, ``a2pm_cache_hit_ratio``,
``a2pm_cache_tier_hits_total{tier}`` (memory, redis, disk: where the hits were found),
``a2pm_store_errors_total{store,part}`` (a shared store that failed: the request went on
without it), ``a2pm_engine_info{engine}``, and for localization
``a2pm_localize_stage_seconds{stage}`` (decode, queue, load, features, retrieval, matching,
correspondences, pose, total), ``a2pm_localizations_total{result}`` (localized,
not_localized) and ``a2pm_maps`` (maps in the maps dir, read at each scrape).  The names are the same under both engines.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import CONTENT_TYPE_LATEST

__all__ = ["Metrics", "CONTENT_TYPE_LATEST"]

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 16, 32, 64, 128)


class Metrics:
    def __init__(self, engine=None):
        r = self.registry = CollectorRegistry()
        self.requests = Counter("a2pm_requests", "HTTP requests by route and status",
                                ["route", "status"], registry=r)
        self.latency = Histogram("a2pm_request_seconds", "request latency by route", ["route"],
                                 buckets=_BUCKETS, registry=r)
        self.stages = Histogram("a2pm_stage_seconds", "time per pipeline stage", ["stage"],
                                buckets=_BUCKETS, registry=r)
        self.cache = Counter("a2pm_cache_lookups", "per-image cache lookups", ["product", "result"],
                             registry=r)
        self.restarts = Counter("a2pm_worker_restarts", "workers replaced after dying", registry=r)
        self.tiers = Counter("a2pm_cache_tier_hits", "per-image cache hits by the tier that "
                             "answered", ["tier"], registry=r)
        self.store_errors = Counter("a2pm_store_errors", "failed operations of a shared store "
                                    "(the request went on without it)", ["store", "part"],
                                    registry=r)
        self.localize_stages = Histogram("a2pm_localize_stage_seconds",
                                         "time per localization stage", ["stage"],
                                         buckets=_BUCKETS, registry=r)
        self.localizations = Counter("a2pm_localizations", "localization queries answered, "
                                     "by result", ["result"], registry=r)
        self.jobs = Histogram("a2pm_job_seconds", "seconds a job ran on a worker (replica), by "
                              "job (match, prepare) and worker index", ["job", "worker"],
                              buckets=_BUCKETS, registry=r)
        self.job_waits = Histogram("a2pm_job_wait_seconds", "seconds a job waited for a worker "
                                   "(replica)", ["job"], buckets=_BUCKETS, registry=r)
        self.splits = Counter("a2pm_prepare_split", "matches by how their images were prepared "
                              "(split: on two workers at once; busy, seen, same, plain, off, "
                              "fallback: by the match job)", ["decision"], registry=r)
        self._hits = self._lookups = 0
        Gauge("a2pm_cache_hit_ratio", "cached products found / looked up (since start)",
              registry=r).set_function(lambda: self._hits / self._lookups if self._lookups else 0.0)
        if engine is not None:
            Gauge("a2pm_queue_depth", "admitted requests waiting for a worker",
                  registry=r).set_function(lambda: engine.queued)
            Gauge("a2pm_inflight", "admitted requests (waiting or running)",
                  registry=r).set_function(lambda: engine.admitted)
            Gauge("a2pm_workers_ready", "workers (replicas) up and warmed",
                  registry=r).set_function(lambda: engine.ready_workers)
            Gauge("a2pm_engine_info", "the engine running the jobs", ["engine"],
                  registry=r).labels(engine=engine.kind).set(1)
            engine.on_restart = self.restarts.inc

    def observe_request(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route=route, status=str(status)).inc()
        self.latency.labels(route=route).observe(seconds)

    def observe_stages(self, timings: dict) -> None:
        for stage, seconds in timings.items():
            self.stages.labels(stage=stage).observe(seconds)

    def observe_jobs(self, jobs: list[dict], decision: str | None) -> None:
        """The jobs of one request (:func:`service.prepare_split.job_record`) and, for a
        match, how its images were prepared."""
        for job in jobs:
            name = job["job"].rstrip("01")
            self.jobs.labels(job=name, worker=str(job["worker"])).observe(job["seconds"])
            self.job_waits.labels(job=name).observe(job["queue"])
        if decision is not None:
            self.splits.labels(decision=decision).inc()

    def watch_maps(self, count) -> None:
        """``a2pm_maps``: ``count()`` at each scrape."""
        Gauge("a2pm_maps", "localization maps in the maps dir",
              registry=self.registry).set_function(count)

    def observe_localize(self, timings: dict, localized: bool) -> None:
        for stage, seconds in timings.items():
            self.localize_stages.labels(stage=stage).observe(seconds)
        self.localizations.labels(result="localized" if localized else "not_localized").inc()

    def observe_cache(self, hits: dict) -> None:
        for product, hit in hits.items():
            product = product.rstrip("01")  # segmentation0/1 -> segmentation
            self.cache.labels(product=product, result="hit" if hit else "miss").inc()
            self._lookups += 1
            self._hits += bool(hit)

    def observe_tiers(self, tiers: dict) -> None:
        """A job's cache counters (:data:`service.worker.TIER_COUNTERS`, their change)."""
        for tier in ("memory", "redis", "disk"):
            if tiers.get(f"{tier}_hits"):
                self.tiers.labels(tier=tier).inc(tiers[f"{tier}_hits"])
        if tiers.get("redis_errors"):
            self.store_error("cache", tiers["redis_errors"])

    def store_error(self, part: str, n: int = 1) -> None:
        self.store_errors.labels(store="redis", part=part).inc(n)

    def render(self) -> bytes:
        return generate_latest(self.registry)
