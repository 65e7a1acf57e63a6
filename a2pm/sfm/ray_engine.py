"""``--engine ray``: the per-image and per-pair work of a batch as calls to Ray actors.

The driver (the command) connects to a cluster (``address``: ``auto``, ``host:port`` of
``ray start --head``, ``ray://host:10001``; default ``$RAY_ADDRESS``, else a local
cluster started for the run and stopped after it), starts ``workers`` actors that each
hold a :class:`~a2pm.pipeline.Pipeline` (the models loaded once per actor), and sends
them work in two waves, as :class:`a2pm.sfm.engines.LocalEngine` does in one process:

1. every image once (its encoded bytes put in Ray's object store once), each to one
   actor: the actor prepares it into the cache (features, segmentation, area products);
2. the pairs, each to whichever actor is free; the actor finds both images' products in
   the cache and returns the pair's matches, which the driver stores as they arrive.

The cache is what makes "each image once" hold across actors: actors on one machine
share its disk cache (``cache_dir``, default the node's :func:`~a2pm.cache.default_cache_dir`);
actors on several machines need a shared Redis (``redis_url``, default
``$A2PM_REDIS_URL``), or an image is prepared again on each machine that matches it
(counted in ``stats()["extractions"]``).  Only the driver reads image files and writes
results, so the cluster's nodes need neither the images folder nor the output folder.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import A2PMError, ConfigError, InputError
from ._io import Camera, PairStore
from .engines import local_descriptors, pipeline_stats, prepare_options, skip
from .match import progress_bar

__all__ = ["RayEngine", "MatchActor", "check_reachable", "ACTOR_RESTARTS"]

log = logging.getLogger(__name__)


#: how often an actor is restarted (and its call retried) after its process died; choice:
#: a flaky node is survived, a call that kills every worker it meets is not retried forever
ACTOR_RESTARTS = 3


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """A clear error before any work when ``address`` (``host:port`` or ``ray://host:port``)
    does not answer; ``None``, ``local`` and ``auto`` are left to ``ray.init``."""
    import socket
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address in (None, "local", "auto"):
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--address: expected auto, host:port or ray://host:port, got "
                          f"{address!r}", field="address")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise A2PMError(f"--address {address}: the Ray cluster does not answer ({exc}); "
                        "is `ray start --head` running there?") from None


class MatchActor:
    """One worker's pipeline (made a Ray actor by :class:`RayEngine`)."""

    def __init__(self, options: Mapping, cameras: Mapping[str, Camera] | None,
                 rotations: Sequence[int], rotation_min_inliers: int, threads: int,
                 cache_dir: str | None, redis_url: str | None):
        import torch

        from ..cache import Cache
        from ..pipeline import Pipeline
        torch.set_num_threads(max(1, threads))
        self.pipeline = Pipeline(cache=Cache(cache_dir, redis_url=redis_url))
        self.options, self.cameras = dict(options), cameras
        self.rotations, self.rotation_min_inliers = tuple(rotations), rotation_min_inliers

    def _image(self, name: str, data: bytes) -> np.ndarray:
        from ..image_io import decode_image
        return decode_image(data, field=f"image {name}", name=name)

    def prepare(self, name: str, data: bytes, descriptors: bool):
        """``(name, descriptors or None, None)``, or ``(name, None, reason)`` for a file that
        does not decode (the driver skips it)."""
        try:
            image = self._image(name, data)
        except InputError as exc:
            return name, None, exc.message
        self.pipeline.prepare(image, **prepare_options(self.options))
        return name, (local_descriptors(self.pipeline, image, self.options)
                      if descriptors else None), None

    def match(self, name0: str, data0: bytes, name1: str, data1: bytes):
        from .match import match_rotated, record_from_pipeline
        c0 = self.cameras[name0] if self.cameras else None
        c1 = self.cameras[name1] if self.cameras else None
        r, _ = match_rotated(self.pipeline, self._image(name0, data0), self._image(name1, data1),
                             None if c0 is None else c0.K, None if c1 is None else c1.K,
                             self.options, self.rotations, self.rotation_min_inliers)
        return record_from_pipeline(name0, name1, r, c0, c1)

    def stats(self) -> dict:
        return pipeline_stats(self.pipeline)


class RayEngine:
    """The batch on a Ray cluster; see the module's text."""

    name = "ray"

    def __init__(self, images_dir: Path, options: Mapping,
                 cameras: Mapping[str, Camera] | None, workers: int | None = None,
                 address: str | None = None, rotations: Sequence[int] = (0,),
                 rotation_min_inliers: int = 15, progress: bool = True,
                 cache_dir: str | None = None, redis_url: str | None = None):
        self.images_dir, self.options, self.cameras = Path(images_dir), dict(options), cameras
        self.workers, self.progress = workers, progress
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.rotations, self.rotation_min_inliers = tuple(rotations), rotation_min_inliers
        self.cache_dir = cache_dir or os.environ.get("A2PM_CACHE_DIR")
        self.redis_url = redis_url or os.environ.get("A2PM_REDIS_URL") or None
        self._actors: list = []
        self._refs: dict[str, object] = {}
        self._started_local = False
        self._stdout = None

    # -- the cluster -----------------------------------------------------------------
    def _start(self) -> None:
        if self._actors:
            return
        try:
            import ray
        except ImportError:
            raise ConfigError("--engine ray needs Ray (pip install 'ray[serve]')",
                              field="engine") from None
        # Ray prints its own notices (a task retried, a worker died) on the driver's stdout;
        # they go to stderr while the engine runs, so the command's stdout stays its answer
        self._stdout, sys.stdout = sys.stdout, sys.stderr
        if not ray.is_initialized():
            try:
                # "local": a cluster of this run's own (never one that `ray start` left)
                ray.init(address=self.address or "local", log_to_driver=False,
                         include_dashboard=False if not self.address else None,
                         logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise A2PMError(f"--address {self.address}: cannot join the Ray cluster "
                                f"({exc})") from None
            self._started_local = not self.address
        cpus = int(ray.cluster_resources().get("CPU", 1))
        # choice: 2 CPUs an actor by default (the pool's finding: one image a core, and
        # LightGlue gains little past 2 threads); --workers sets the count, the CPUs shared
        workers = self.workers or max(1, cpus // 2)
        per_actor = max(1, cpus // workers)
        # a worker process that dies (killed, out of memory, its node gone) is started again
        # and its call retried on it: the run goes on (max_restarts, max_task_retries)
        remote = ray.remote(num_cpus=per_actor, max_restarts=ACTOR_RESTARTS,
                            max_task_retries=ACTOR_RESTARTS)(MatchActor)
        self._actors = [remote.remote(self.options, self.cameras, self.rotations,
                                      self.rotation_min_inliers, per_actor, self.cache_dir,
                                      self.redis_url) for _ in range(workers)]
        log.info("ray: %d actor(s) of %d CPU(s) on a cluster of %d CPUs", workers, per_actor,
                 cpus)

    def _ref(self, name: str):
        """The image's encoded bytes in the object store, put once."""
        import ray
        if name not in self._refs:
            path = self.images_dir / name
            try:
                self._refs[name] = ray.put(path.read_bytes())
            except OSError as exc:
                raise A2PMError(f"image {name}: cannot read {path} ({exc})") from None
        return self._refs[name]

    def _run(self, calls: list, desc: str, unit: str, on_result) -> None:
        """Each call ``(method_name, args)`` on the next free actor; ``on_result`` per
        answer as it arrives (in the order they finish)."""
        import ray
        from ray.util import ActorPool
        pool = ActorPool(self._actors)
        with progress_bar(len(calls), self.progress, desc, unit) as bar:
            try:
                for result in pool.map_unordered(
                        lambda actor, call: getattr(actor, call[0]).remote(*call[1]), calls):
                    on_result(result)
                    bar.update(1)
            except ray.exceptions.RayError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, A2PMError):
                    raise cause from None
                raise A2PMError(f"--engine ray: a worker failed ({type(exc).__name__}: "
                                f"{str(exc).splitlines()[0] if str(exc) else ''}); the pairs "
                                "stored so far are kept: run the command again to resume"
                                ) from None

    # -- the engine's two steps ----------------------------------------------------------
    def prepare(self, names: Sequence[str], descriptors: bool = False
                ) -> tuple[dict[str, np.ndarray] | None, dict[str, str]]:
        self._start()
        out: dict[str, np.ndarray] = {}
        skipped: dict[str, str] = {}

        def keep(result):
            name, desc, error = result
            if error is not None:
                skipped[name] = skip(name, InputError(error))
            elif descriptors:
                out[name] = np.asarray(desc)
        self._run([("prepare", (n, self._ref(n), descriptors)) for n in names],
                  "a2pm: images", "image", keep)
        return (out if descriptors else None), skipped

    def match(self, todo: Sequence[tuple[str, str]], store: PairStore) -> int:
        self._start()
        self._run([("match", (a, self._ref(a), b, self._ref(b))) for a, b in todo],
                  "a2pm: pairs", "pair", store.write)
        return len(todo)

    def stats(self) -> list[dict]:
        """Each actor's pid and extraction counters (an image prepared twice shows here)."""
        import ray
        return ray.get([a.stats.remote() for a in self._actors]) if self._actors else []

    def close(self) -> None:
        if self._stdout is not None:
            sys.stdout, self._stdout = self._stdout, None
        if not self._actors and not self._started_local:
            return
        import ray
        for actor in self._actors:
            ray.kill(actor)
        self._actors, self._refs = [], {}
        if self._started_local:
            ray.shutdown()
            self._started_local = False
