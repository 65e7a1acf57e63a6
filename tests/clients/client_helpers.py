"""Helpers of the client tests: a real ``a2pm serve`` on a free loopback port.

(A module of its own, not conftest.py: test modules import it by a name no other folder uses.)"""

from __future__ import annotations

import numpy as np

from service.launch import ServerProcess

CHEAP = {"A2PM_AREA": "none", "A2PM_MATCHER": "sift", "A2PM_WARMUP_AREA": "none",
         "A2PM_WARMUP_MATCHER": "sift"}
H_01 = np.array([[1.02, 0.03, -5.0], [-0.02, 1.0, 4.0], [0.0, 0.0, 1.0]])


def launch_with(tmp_path_factory, area: str, matcher: str, size: int) -> ServerProcess:
    """One worker serving ``area`` + ``matcher`` at ``size`` by default, warmed up with them."""
    return launch(tmp_path_factory, workers=1, env={
        "A2PM_AREA": area, "A2PM_MATCHER": matcher, "A2PM_SIZE": str(size),
        "A2PM_WARMUP_AREA": area, "A2PM_WARMUP_MATCHER": matcher})


def launch(tmp_path_factory, workers: int = 1, env: dict | None = None) -> ServerProcess:
    root = tmp_path_factory.mktemp("server")
    return ServerProcess(workers=workers, env={"A2PM_CACHE_DIR": str(root / "cache"), **(env or {})},
                         log_path=root / "server.log").start()
