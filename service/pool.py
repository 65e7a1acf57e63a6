"""The worker pool: N spawned processes, a bounded queue, deadlines, replacement of the dead.

Each worker (:mod:`service.worker`) owns one duplex pipe; the pool hands a job to an
idle worker and waits for its answer in a thread, so the event loop never blocks.
Admission is bounded: at most ``workers + queue_size`` requests are admitted at
once, the next one gets 503 with ``Retry-After`` immediately (:meth:`WorkerPool.admit`,
called by :class:`service.limits.Admission` before a request's body is read).  A request's
deadline covers its wait for a worker and the work itself (504 past it; a worker
still busy with an abandoned job finishes it and comes back to the pool).  A
worker that dies (a crash, ``kill -9``) fails only the job it was running (502)
and is replaced by a fresh process; jobs waiting in the queue go to the others.  The
death is seen at once: the thread waiting for an answer waits on the pipe and on the
process's sentinel together (:func:`multiprocessing.connection.wait`), so a killed worker
wakes it the moment the process is gone, even where something else still holds the other
end of the pipe open; nothing of the dead worker holds back the others (its place in the
pool is not given back until its replacement is ready, and a cache lease it held is taken
over at once by the next process that wants it: :meth:`a2pm.cache.Cache.get_or_compute`).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing as mp
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import wait as wait_any

from .engine import Engine
from .errors import DeadlineExceeded, Internal, WorkerDied, from_library
from .settings import Settings
from .worker import worker_main

__all__ = ["WorkerPool"]

log = logging.getLogger(__name__)

class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, index: int, ctx, settings: dict, threads: int):
        self.index = index
        parent, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=worker_main, args=(child, settings, threads),
                                name=f"a2pm-worker-{index}", daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        self.info: dict | None = None
        self.jobs = 0
        self.busy = False
        self.started = time.monotonic()

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.is_alive()

    def _receive(self, timeout: float | None = None):
        """The worker's next message; WorkerDied the moment its process ends without one
        (the pipe and the process sentinel are waited on together, no polling)."""
        woke = wait_any([self.conn, self.proc.sentinel], timeout)
        if not woke:
            raise TimeoutError(f"worker {self.index} did not answer in {timeout:.0f} s")
        try:
            if self.conn in woke or self.conn.poll(0):  # it may have answered just before it went
                return self.conn.recv()
        except (EOFError, OSError):
            pass
        self.proc.join(1.0)  # the sentinel fired: reap it, for its exit code
        raise WorkerDied(f"worker {self.index} (pid {self.pid}) died "
                         f"(exit code {self.proc.exitcode})")

    def wait_ready(self, timeout: float) -> dict:
        kind, info = self._receive(timeout)
        if kind != "ready":
            raise RuntimeError(info.get("message", "worker failed to start") + "\n"
                               + info.get("traceback", ""))
        self.info = info
        return info

    def call(self, op: str, payload) -> tuple[str, dict]:
        try:
            self.conn.send((op, payload))
        except (BrokenPipeError, OSError):
            raise WorkerDied(f"worker {self.index} (pid {self.pid}) died") from None
        return self._receive()

    def stop(self, timeout: float = 5.0) -> None:
        try:
            self.conn.send(("stop", None))
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout)
        self.conn.close()


class WorkerPool(Engine):
    """``await pool.run(op, payload, deadline)``; ``deadline`` is a ``time.monotonic()`` instant."""

    kind = "embedded"

    def __init__(self, settings: Settings, start_timeout_s: float = 600.0):
        super().__init__(settings)
        self.size = settings.workers
        self.start_timeout_s = start_timeout_s
        self._ctx = mp.get_context("spawn")
        self._worker_settings = {**settings.model_dump(), "cache_dir": str(settings.resolved_cache_dir())}
        self._threads = settings.torch_threads()
        self._workers: list[_Worker | None] = [None] * self.size
        self._executor = ThreadPoolExecutor(max_workers=self.size + 4, thread_name_prefix="a2pm-pool")
        self._idle: asyncio.Queue | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()
        self.restarts = 0

    @property
    def capacity(self) -> int:
        return self.settings.workers + self.settings.queue_size

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Spawn the workers; they warm up in the background (see :attr:`ready`)."""
        self._loop = asyncio.get_running_loop()
        self._idle = asyncio.Queue()
        threading.Thread(target=self._start_all, name="a2pm-pool-start", daemon=True).start()

    def _spawn(self, index: int) -> _Worker:
        w = _Worker(index, self._ctx, self._worker_settings, self._threads)
        with self._lock:
            self._workers[index] = w
        return w

    def _start_all(self) -> None:
        workers = [self._spawn(i) for i in range(self.size)]
        for w in workers:
            try:
                w.wait_ready(self.start_timeout_s)
            except Exception as exc:  # noqa: BLE001 - reported by /readyz
                self.start_error = f"worker {w.index}: {exc}"
                log.error("a2pm worker %d failed to start: %s", w.index, exc)
                continue
            self._give_back(w)
        self.started = self.start_error is None

    def _give_back(self, w: _Worker) -> None:
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._idle.put_nowait, w)

    def _replace(self, dead: _Worker) -> None:
        """Start a new worker in ``dead``'s slot (in a thread of its own)."""
        with self._lock:
            if self._workers[dead.index] is not dead or self.draining:
                return
            self.restarts += 1
        if self.on_restart:
            self.on_restart()
        log.warning("a2pm worker %d (pid %s) died (exit code %s); starting a new one",
                    dead.index, dead.pid, dead.proc.exitcode)
        try:
            dead.conn.close()
        except OSError:
            pass
        for attempt in range(3):
            w = self._spawn(dead.index)
            try:
                w.wait_ready(self.start_timeout_s)
            except Exception as exc:  # noqa: BLE001
                log.error("replacement worker %d failed to start (%s)", dead.index, exc)
                w.stop(1.0)
                time.sleep(2.0 * (attempt + 1))
                continue
            self._give_back(w)
            return
        self.start_error = f"worker {dead.index} could not be restarted"

    def _replace_later(self, dead: _Worker) -> None:
        threading.Thread(target=self._replace, args=(dead,), daemon=True,
                         name=f"a2pm-replace-{dead.index}").start()

    @property
    def ready_workers(self) -> int:
        with self._lock:
            return sum(1 for w in self._workers if w is not None and w.info is not None and w.alive())

    def describe(self) -> list[dict]:
        with self._lock:
            workers = list(self._workers)
        return [{"index": i, "pid": w.pid if w else None,
                 "ready": bool(w and w.info is not None and w.alive()),
                 "busy": bool(w and w.busy), "jobs": w.jobs if w else 0,
                 "threads": self._threads,
                 "warmup_s": (w.info or {}).get("warmup_s") if w else None,
                 "warmup_error": (w.info or {}).get("warmup_error") if w else None}
                for i, w in enumerate(workers)]

    def versions(self) -> dict:
        with self._lock:
            for w in self._workers:
                if w is not None and w.info is not None:
                    return dict(w.info.get("versions", {}))
        return {}

    async def shutdown(self, drain_s: float | None = None) -> None:
        """Refuse new work, wait (up to ``drain_s``) for admitted requests, stop the workers."""
        self.draining = True
        end = time.monotonic() + (self.settings.drain_s if drain_s is None else drain_s)
        while self.admitted > 0 and time.monotonic() < end:
            await asyncio.sleep(0.05)
        with self._lock:
            workers = [w for w in self._workers if w is not None]
        await asyncio.get_running_loop().run_in_executor(
            None, lambda: [w.stop() for w in workers])
        self._executor.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ work
    def _call(self, w: _Worker, op: str, payload):
        w.busy = True
        try:
            result = w.call(op, payload)
        except WorkerDied:
            w.busy = False
            self._replace_later(w)
            raise
        w.busy = False
        w.jobs += 1
        self._give_back(w)
        return result

    def accepting(self) -> bool:
        return self._idle is not None

    def reserve(self, n: int) -> list[_Worker] | None:
        """``n`` idle workers taken at once for one request's jobs (each given to one
        :meth:`run` as ``worker=``, which gives it back), or None when fewer are idle."""
        if self._idle is None or self._idle.qsize() < n:
            return None
        taken = []
        while len(taken) < n and not self._idle.empty():
            w = self._idle.get_nowait()
            if w.alive():
                taken.append(w)
            else:
                self._replace_later(w)
        if len(taken) < n:
            for w in taken:
                self._idle.put_nowait(w)
            return None
        return taken

    def unreserve(self, workers: list) -> None:
        for w in workers:
            self._give_back(w)

    def borrow_threads(self, n: int) -> int | None:
        """The workers of one machine share its cores: ``n`` workers' threads."""
        return self._threads * n if n > 1 else None

    def overload_message(self) -> str:
        return (f"all {self.size} workers are busy and the queue of "
                f"{self.settings.queue_size} is full; retry later")

    async def run(self, op: str, payload, deadline: float, admitted: bool = False,
                  worker: _Worker | None = None) -> dict:
        """Run one job on a worker; returns the worker's result dict or raises a ServiceError.

        ``admitted``: the caller holds a place from :meth:`admit` already (it releases it);
        ``worker``: one of :meth:`reserve`'s, instead of the next idle one.  The result has
        ``worker`` (its index) and ``queue_s`` (the wait for a worker) added."""
        if not admitted:
            refusal = self.admit()
            if refusal is not None:
                raise refusal
        t_wait = time.monotonic()
        try:
            while worker is None:
                remaining = deadline - time.monotonic()
                try:
                    w = await asyncio.wait_for(self._idle.get(), max(remaining, 0.0))
                except (asyncio.TimeoutError, TimeoutError):
                    raise DeadlineExceeded(f"no worker became free within the deadline of "
                                           f"{self.settings.deadline_s:g} s") from None
                if w.alive():
                    worker = w
                    break
                self._replace_later(w)  # died while idle: its slot restarts, try another
            w = worker
            queue_s = time.monotonic() - t_wait
            if deadline - time.monotonic() <= 0:
                self._idle.put_nowait(w)
                raise DeadlineExceeded(f"the deadline of {self.settings.deadline_s:g} s passed "
                                       "while waiting for a worker")
            self.busy += 1
            try:
                fut = asyncio.get_running_loop().run_in_executor(self._executor, self._call, w, op, payload)
                try:
                    kind, data = await asyncio.wait_for(asyncio.shield(fut),
                                                        max(deadline - time.monotonic(), 0.0))
                except (asyncio.TimeoutError, TimeoutError):
                    raise DeadlineExceeded(f"the request took longer than its deadline of "
                                           f"{self.settings.deadline_s:g} s") from None
            finally:
                self.busy -= 1
        finally:
            if not admitted:
                self.release()
        if kind == "ok":
            return {**data, "worker": w.index, "queue_s": queue_s}
        if kind == "error":
            if data.get("traceback"):
                log.error("worker job failed:\n%s", data["traceback"])
            raise from_library(data)
        raise Internal(f"unexpected answer {kind!r} from a worker")
