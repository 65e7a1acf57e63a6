"""Prometheus metrics of one app (its own registry, so two apps in a process do not clash).

``a2pm_requests_total{route,status}``, ``a2pm_request_seconds{route}``,
``a2pm_stage_seconds{stage}`` (pipeline stages and queue / decode), ``a2pm_queue_depth``,
``a2pm_inflight``, ``a2pm_workers_ready``, ``a2pm_worker_restarts_total``,
``a2pm_cache_lookups_total{product,result}`` and ``a2pm_cache_hit_ratio``.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client import CONTENT_TYPE_LATEST

__all__ = ["Metrics", "CONTENT_TYPE_LATEST"]

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2, 4, 8, 16, 32, 64, 128)


class Metrics:
    def __init__(self, pool=None):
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
        self._hits = self._lookups = 0
        Gauge("a2pm_cache_hit_ratio", "cached products found / looked up (since start)",
              registry=r).set_function(lambda: self._hits / self._lookups if self._lookups else 0.0)
        if pool is not None:
            Gauge("a2pm_queue_depth", "admitted requests waiting for a worker",
                  registry=r).set_function(lambda: pool.queued)
            Gauge("a2pm_inflight", "admitted requests (waiting or running)",
                  registry=r).set_function(lambda: pool.admitted)
            Gauge("a2pm_workers_ready", "workers up and warmed",
                  registry=r).set_function(lambda: pool.ready_workers)
            pool.on_restart = self.restarts.inc

    def observe_request(self, route: str, status: int, seconds: float) -> None:
        self.requests.labels(route=route, status=str(status)).inc()
        self.latency.labels(route=route).observe(seconds)

    def observe_stages(self, timings: dict) -> None:
        for stage, seconds in timings.items():
            self.stages.labels(stage=stage).observe(seconds)

    def observe_cache(self, hits: dict) -> None:
        for product, hit in hits.items():
            product = product.rstrip("01")  # segmentation0/1 -> segmentation
            self.cache.labels(product=product, result="hit" if hit else "miss").inc()
            self._lookups += 1
            self._hits += bool(hit)

    def render(self) -> bytes:
        return generate_latest(self.registry)
