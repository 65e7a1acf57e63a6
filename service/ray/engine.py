"""The Ray engine: jobs go to the ``Matcher`` deployment through a DeploymentHandle.

It runs in each ingress replica.  What Ray Serve decides, it keeps: which replica takes
a job (Serve's router), how many run at once per replica (``max_ongoing_requests``),
how many wait per caller (``max_queued_requests``: past that Serve raises
BackPressureError, answered here as our 503 + Retry-After), replica restarts and
autoscaling.  What the service promises, it maps: a replica that dies under a job is
502 ``worker_died`` (the controller starts a new one), the deadline is 504 (the queued
or running call is cancelled), a deployment that is not up is 503 ``not_ready``.

The replicas are read from the Serve controller once a second (their state, pid and
node), for ``/readyz`` (ready while one replica runs), ``/v1/info`` and
``a2pm_workers_ready``.  Admission before the body is read (:meth:`Engine.admit`)
counts against ``running replicas x max_ongoing_requests + max_queued_requests``, the
same bound Serve enforces for this caller, so a full service refuses before decoding.
"""

from __future__ import annotations

import asyncio
import logging
import time

from ..engine import Engine
from ..errors import DeadlineExceeded, Internal, NotReady, WorkerDied, from_library
from ..settings import Settings

__all__ = ["RayEngine", "APP_NAME", "MATCHER"]

log = logging.getLogger(__name__)

APP_NAME = "a2pm"     # the Serve application (serve.run name, deploy/serve.yaml)
MATCHER = "Matcher"   # the deployment whose replicas hold the pipelines
_POLL_S = 1.0


class RayEngine(Engine):
    kind = "ray"

    def __init__(self, settings: Settings, handle, app_name: str = APP_NAME):
        super().__init__(settings)
        self.handle = handle
        self.app_name = app_name
        self.size = settings.ray_min_replicas
        self._replicas: list[dict] = []
        self._seen: set[str] = set()   # replica ids seen: a new one at the same target replaced one
        self._target = 0
        self._versions: dict = {}
        self._poller: asyncio.Task | None = None
        self._per_replica = settings.ray_max_ongoing_requests

    # -- state
    @property
    def capacity(self) -> int:
        return max(1, self.ready_workers) * self._per_replica + self.settings.queue_size

    @property
    def ready_workers(self) -> int:
        return sum(1 for r in self._replicas if r["ready"])

    def accepting(self) -> bool:
        return self.started

    def overload_message(self) -> str:
        return (f"all {self.ready_workers} replicas are busy and the queue of "
                f"{self.settings.queue_size} is full; retry later")

    def describe(self) -> list[dict]:
        return [dict(r) for r in self._replicas]

    def versions(self) -> dict:
        return dict(self._versions)

    def start(self) -> None:
        self._poller = asyncio.get_running_loop().create_task(self._poll())

    async def _poll(self) -> None:
        while not self.draining:
            try:
                await asyncio.to_thread(self._refresh)
                self.started = True
            except Exception as exc:  # noqa: BLE001 - the controller is busy or restarting
                log.warning("could not read the replicas from the Serve controller: %s", exc)
            await asyncio.sleep(_POLL_S)

    def _refresh(self) -> None:
        from ray.serve.context import _get_global_client
        details = _get_global_client().get_serve_details()
        dep = details["applications"][self.app_name]["deployments"][MATCHER]
        self.size = int(dep.get("target_num_replicas") or self.size)
        old = {r["replica_id"]: r for r in self._replicas}
        replicas = []
        for i, r in enumerate(sorted(dep.get("replicas", []), key=lambda r: r["replica_id"])):
            state = str(getattr(r.get("state"), "value", r.get("state")))
            replicas.append({"index": i, "replica_id": r["replica_id"], "pid": r.get("pid"),
                             "node": r.get("node_ip"), "state": state, "ready": state == "RUNNING",
                             "busy": False, "jobs": old.get(r["replica_id"], {}).get("jobs", 0),
                             "threads": max(1, int(self.settings.ray_replica_cpus))})
        target = int(dep.get("target_num_replicas") or 0)
        new = {r["replica_id"] for r in replicas} - self._seen
        if self._seen and target <= self._target and self.on_restart:  # replaced, not added
            for _ in new:
                self.on_restart()
        self._seen |= new
        self._target = target
        self._replicas = replicas

    async def shutdown(self, drain_s: float | None = None) -> None:
        self.draining = True
        end = time.monotonic() + (self.settings.drain_s if drain_s is None else drain_s)
        while self.admitted > 0 and time.monotonic() < end:
            await asyncio.sleep(0.05)
        if self._poller is not None:
            self._poller.cancel()

    # -- work
    def reserve(self, n: int) -> list | None:
        """``n`` places when this ingress sees ``n`` replica slots free (running replicas x
        max_ongoing_requests, less its own jobs running); Serve's router then puts the
        concurrent jobs on free replicas.  Other ingress replicas' jobs are not seen."""
        free = self.ready_workers * self._per_replica - self.busy
        return [None] * n if free >= n else None

    async def run(self, op: str, payload, deadline: float, admitted: bool = False,
                  worker=None) -> dict:
        from ray.exceptions import RayActorError, RayTaskError, WorkerCrashedError
        from ray.serve.exceptions import (BackPressureError, DeploymentUnavailableError,
                                          ReplicaUnavailableError, RequestCancelledError)
        if not admitted:
            refusal = self.admit()
            if refusal is not None:
                raise refusal
        response = None
        self.busy += 1
        t_sent = time.monotonic()
        try:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeadlineExceeded(f"the deadline of {self.settings.deadline_s:g} s passed "
                                       "before the job was sent")
            response = getattr(self.handle, op).remote(payload)
            kind, data = await asyncio.wait_for(response, remaining)
        except (asyncio.TimeoutError, TimeoutError, RequestCancelledError):
            if response is not None:
                response.cancel()
            raise DeadlineExceeded(f"the request took longer than its deadline of "
                                   f"{self.settings.deadline_s:g} s") from None
        except BackPressureError:
            raise self.overloaded() from None
        except (RayActorError, ReplicaUnavailableError, WorkerCrashedError) as exc:
            raise WorkerDied(f"the replica running the request died ({type(exc).__name__}); "
                             "Serve replaces it") from None
        except DeploymentUnavailableError as exc:
            raise NotReady(f"the matcher deployment is not available: {exc}",
                           headers={"Retry-After": "5"}) from None
        except RayTaskError as exc:
            log.error("replica job failed: %s", exc)
            raise Internal(f"the replica failed: {type(exc.cause).__name__}: {exc.cause}") from None
        finally:
            self.busy -= 1
            if not admitted:
                self.release()
        if kind == "ok":
            self._versions = data.get("versions", self._versions)
            index = None
            for r in self._replicas:
                if r["pid"] == data.get("pid"):
                    r["jobs"] += 1
                    index = r["index"]
            # Serve's queue is not seen from here: the round trip less the job's own time
            ran = data.get("seconds", data.get("timings", {}).get("pipeline", 0.0))
            return {**data, "worker": index,
                    "queue_s": max(0.0, time.monotonic() - t_sent - float(ran or 0.0))}
        if kind == "error":
            raise from_library(data)
        raise Internal(f"unexpected answer {kind!r} from a replica")
