"""The two deployments of the a2pm Serve application and its builder.

``Matcher``
    Each replica holds one :class:`a2pm.pipeline.Pipeline` (built and warmed up as an
    embedded worker is: :func:`service.worker.build_pipeline`) and runs the same jobs
    (:func:`service.worker.run_job`) on one thread beside its event loop, so health
    checks still answer during a long match.  ``num_cpus`` per replica
    (``A2PM_RAY_REPLICA_CPUS``) and torch / OpenCV threads = the CPUs Ray assigned it;
    ``max_ongoing_requests`` (default 1: one match at a time uses the replica's cores),
    ``max_queued_requests`` = ``A2PM_QUEUE_SIZE``; a fixed ``num_replicas`` or, with
    ``A2PM_RAY_MAX_REPLICAS`` above ``A2PM_RAY_MIN_REPLICAS``, an ``autoscaling_config``
    (``target_ongoing_requests`` = ``A2PM_RAY_TARGET_ONGOING_REQUESTS``).
``Ingress``
    The HTTP app itself: :func:`service.app.create_app` with a
    :class:`service.ray.engine.RayEngine` on a handle to ``Matcher`` -- the same routes,
    schemas, error bodies, limits and OpenAPI as the embedded service.  It reserves no
    CPU (choice: it decodes images, bounded by ``A2PM_DECODE_THREADS``, and waits;
    the cores go to the matchers) and takes many requests at once (our own admission,
    not Serve's default of 5, decides who waits).

:func:`build_app` is the application builder that ``serve run service.ray.deployments:build_app``,
``deploy/serve.yaml`` and a KubeRay RayService import; its ``args`` are settings
(the names of :class:`service.settings.Settings`, ``A2PM_*`` variables fill the rest).
A ``deployments:`` section of a Serve config overrides the options chosen here.
"""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

from ray import serve

from ..settings import Settings
from .engine import APP_NAME, MATCHER, RayEngine

__all__ = ["Matcher", "Ingress", "build_app", "settings_from", "matcher_options",
           "ingress_options", "APP_NAME"]

INGRESS = "Ingress"


def _assigned_threads(default: float) -> int:
    import ray
    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", default)
    return max(1, int(round(cpus)))


@serve.deployment(name=MATCHER)
class Matcher:
    """One Pipeline; ``match`` / ``prepare`` answer ``(kind, data)`` like a worker's pipe."""

    def __init__(self, settings: dict):
        from ..worker import build_pipeline
        s = Settings(**settings)
        worker_settings = {**s.model_dump(), "cache_dir": str(s.resolved_cache_dir())}
        self.threads = _assigned_threads(s.ray_replica_cpus)
        self.pipeline, self.info = build_pipeline(worker_settings, self.threads)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="a2pm-matcher")

    async def _job(self, op: str, payload):
        from ..worker import run_job
        return await asyncio.get_running_loop().run_in_executor(
            self._executor, run_job, self.pipeline, op, payload)

    async def match(self, payload: dict):
        return await self._job("match", payload)

    async def prepare(self, payload: dict):
        return await self._job("prepare", payload)

    async def localize(self, payload: dict):
        """One query in a map: the replica loads the map from the maps dir (the path the
        ingress resolved: shared storage across machines) once and keeps it."""
        return await self._job("localize", payload)

    async def extend(self, payload: dict):
        """New images registered into a map (the grown copy written beside the maps, on the
        shared storage; the ingress makes it the map's new version)."""
        return await self._job("extend", payload)


@serve.deployment(name=INGRESS)
@serve.ingress()
class Ingress:
    """The FastAPI app of :func:`service.app.create_app`, its jobs sent to ``Matcher``."""

    def __init__(self, settings: dict, matcher):
        self._settings = Settings(**settings)
        self._matcher = matcher

    def __serve_build_asgi_app__(self):
        import os
        os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(self._settings.max_pixels))
        from ..app import create_app
        return create_app(self._settings, engine=RayEngine(self._settings, self._matcher))


def settings_from(args: dict | None) -> Settings:
    """Settings from a builder's ``args`` (setting names; an ``A2PM_`` prefix is dropped,
    names are case-insensitive), the ``A2PM_*`` environment filling the rest."""
    from pydantic import ValidationError

    from a2pm.errors import ConfigError
    overrides = {str(k).lower().removeprefix("a2pm_"): v for k, v in (args or {}).items()}
    unknown = sorted(set(overrides) - set(Settings.model_fields))
    if unknown:
        raise ConfigError(f"unknown setting(s) {', '.join(unknown)}; allowed: "
                          f"{', '.join(Settings.model_fields)}", field=unknown[0])
    try:
        return Settings(**{**overrides, "engine": "ray"})
    except ValidationError as exc:
        e = exc.errors()[0]
        name = ".".join(str(p) for p in e["loc"])
        raise ConfigError(f"setting {name} (A2PM_{name.upper()}): {e['msg']}", field=name) from None


def matcher_options(s: Settings) -> dict:
    """The Matcher's deployment options from the settings (a Serve config may override)."""
    opts = {"ray_actor_options": {"num_cpus": s.ray_replica_cpus},
            "max_ongoing_requests": s.ray_max_ongoing_requests,
            # Serve takes -1 (unbounded) or > 0: no queue (0) is our admission's bound alone
            "max_queued_requests": max(1, s.queue_size),
            "graceful_shutdown_timeout_s": s.drain_s,
            "health_check_period_s": 2.0,  # choice: a dead replica leaves /readyz within ~2 s
            "health_check_timeout_s": 30.0}
    if s.ray_max_replicas > s.ray_min_replicas:
        opts["autoscaling_config"] = {"min_replicas": s.ray_min_replicas,
                                      "max_replicas": s.ray_max_replicas,
                                      "target_ongoing_requests": s.ray_target_ongoing_requests}
    else:
        opts["num_replicas"] = s.ray_min_replicas
    return opts


def ingress_options(s: Settings) -> dict:
    capacity = s.ray_max_replicas * s.ray_max_ongoing_requests + s.queue_size
    return {"ray_actor_options": {"num_cpus": 0},
            "max_ongoing_requests": capacity + 64,  # choice: probes and refusals get through
            "graceful_shutdown_timeout_s": s.drain_s}


def application(s: Settings):
    """The bound application for these settings."""
    d = s.model_dump()
    matcher = Matcher.options(**matcher_options(s)).bind(d)
    return Ingress.options(**ingress_options(s)).bind(d, matcher)


def build_app(args: dict | None = None):
    """The application builder (``import_path: service.ray.deployments:build_app``)."""
    return application(settings_from(args))
