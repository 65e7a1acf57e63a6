"""Run ``a2pm serve`` as a child process on a free loopback port (tests, benchmarks).

>>> with ServerProcess(workers=2, env={"A2PM_AREA": "none"}) as server:
...     httpx.get(server.url + "/readyz")
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

__all__ = ["ServerProcess", "free_port"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``a2pm serve --port P --workers N`` with extra ``A2PM_*`` environment; ready on enter."""

    def __init__(self, workers: int = 1, env: dict | None = None, ready_timeout_s: float = 300.0,
                 log_path: str | os.PathLike | None = None, args: list[str] | None = None):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.workers = workers
        self.env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", **(env or {})}
        self.ready_timeout_s = ready_timeout_s
        self.log_path = Path(log_path) if log_path else None
        self.args = list(args or [])  # more `a2pm serve` options (e.g. --engine ray)
        self.proc: subprocess.Popen | None = None

    def start(self) -> "ServerProcess":
        out = open(self.log_path, "wb") if self.log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from a2pm.cli import main; sys.exit(main())",
             "serve", "--port", str(self.port), "--workers", str(self.workers), *self.args],
            env=self.env, stdout=out, stderr=subprocess.STDOUT if self.log_path else subprocess.DEVNULL)
        self.wait_ready()
        return self

    def wait_ready(self, timeout_s: float | None = None) -> None:
        end = time.monotonic() + (timeout_s or self.ready_timeout_s)
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"a2pm serve exited with status {self.proc.returncode}"
                                   + (f"; see {self.log_path}" if self.log_path else ""))
            try:
                with urllib.request.urlopen(self.url + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"a2pm serve was not ready within {timeout_s or self.ready_timeout_s} s")

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM (graceful: in-flight requests are drained), then SIGKILL past ``timeout_s``."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
