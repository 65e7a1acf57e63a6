"""The engine seam: what the routes need from whatever runs the jobs.

The routes (:mod:`service.routes`) never know how a job is run: they hand it to
``app.state.engine`` and read its state for ``/readyz``, ``/v1/info`` and
``/metrics``.  Two engines implement this class:

* :class:`service.pool.WorkerPool` (``A2PM_ENGINE=embedded``, the default): worker
  processes of this machine;
* :class:`service.ray.engine.RayEngine` (``A2PM_ENGINE=ray``): the replicas of the
  matcher deployment of a Ray Serve application, anywhere in the cluster.

Both take the same jobs (``"match"``, ``"prepare"``: :func:`service.worker.run_job`) and
answer the same result dicts, or raise a :class:`service.errors.ServiceError` (502 when
the process running the job died, 503 when full, 504 past the deadline).

Admission is counted here: at most :attr:`capacity` requests hold a place at once
(:meth:`admit`, called by :class:`service.limits.Admission` before a request's body is
read); past that 503 with ``Retry-After`` at once.
"""

from __future__ import annotations

from .errors import NotReady, Overloaded
from .settings import Settings

__all__ = ["Engine"]


class Engine:
    """The state and the admission shared by the engines; subclasses run the jobs."""

    #: the name in /v1/info and the bench (``embedded`` or ``ray``)
    kind = "embedded"

    def __init__(self, settings: Settings):
        self.settings = settings
        self.admitted = 0          # requests holding a place (waiting or running)
        self.busy = 0              # of which running on a worker / replica
        self.draining = False
        self.started = False
        self.start_error: str | None = None
        self.on_restart = None     # callback(), for the metrics

    # -- what a subclass provides
    size: int = 0                  # workers / replicas wanted

    @property
    def capacity(self) -> int:
        """Requests admitted at once: those running plus those queued."""
        raise NotImplementedError

    @property
    def ready_workers(self) -> int:
        raise NotImplementedError

    def accepting(self) -> bool:
        """False while the engine cannot take a job yet (starting)."""
        return True

    def overload_message(self) -> str:
        raise NotImplementedError

    def start(self) -> None:
        """Called once in the app's lifespan, inside its event loop."""

    async def shutdown(self, drain_s: float | None = None) -> None:
        raise NotImplementedError

    async def run(self, op: str, payload, deadline: float, admitted: bool = False,
                  worker=None) -> dict:
        """Run one job; returns its result dict or raises a ServiceError.  ``deadline``
        is a ``time.monotonic()`` instant; ``admitted``: the caller holds a place already;
        ``worker``: one of :meth:`reserve`'s places."""
        raise NotImplementedError

    def reserve(self, n: int) -> list | None:
        """``n`` idle workers (replicas) for the jobs of one request, each passed to one
        :meth:`run` as ``worker``; None when fewer than ``n`` are idle
        (:mod:`service.prepare_split`)."""
        return None

    def unreserve(self, workers: list) -> None:
        """Give back places of :meth:`reserve` that ran no job."""

    def borrow_threads(self, n: int) -> int | None:
        """torch threads for a job run on one of ``n`` reserved workers while the others stay
        idle (their cores lent to it); None: this engine cannot lend cores."""
        return None

    def describe(self) -> list[dict]:
        """One dict per worker / replica (``/v1/info``'s ``workers``)."""
        raise NotImplementedError

    def versions(self) -> dict:
        return {}

    # -- shared
    @property
    def ready(self) -> bool:
        return self.started and not self.draining and self.ready_workers > 0

    @property
    def queued(self) -> int:
        """Admitted requests that wait for a worker."""
        return max(0, self.admitted - self.busy)

    def admit(self) -> NotReady | Overloaded | None:
        """Take a place for one request (None: admitted, give it back with :meth:`release`),
        or the error to answer at once: draining, not started, or every place taken."""
        if self.draining:
            return NotReady("the service is shutting down", headers={"Retry-After": "5"})
        if not self.accepting():
            return NotReady("the workers are starting", headers={"Retry-After": "5"})
        if self.admitted >= self.capacity:
            return self.overloaded()
        self.admitted += 1
        return None

    def overloaded(self) -> Overloaded:
        return Overloaded(self.overload_message(),
                          headers={"Retry-After": str(self.settings.retry_after_s)})

    def release(self) -> None:
        self.admitted -= 1
