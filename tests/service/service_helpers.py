"""Helpers of the service tests: a real ``a2pm serve`` on a free loopback port, small images.

(A module of its own, not conftest.py: test modules import it by a name no other folder uses.)"""

from __future__ import annotations

import cv2
import httpx
import numpy as np
import pytest

from service.launch import ServerProcess

# choice: the cheap settings where the model does not matter (no network in the workers)
CHEAP = {"A2PM_AREA": "none", "A2PM_MATCHER": "sift", "A2PM_WARMUP_AREA": "none",
         "A2PM_WARMUP_MATCHER": "sift"}

# image 1 = image 0 under this homography (pixel-centre convention, both 320 x 240)
H_01 = np.array([[1.02, 0.03, -5.0], [-0.02, 1.0, 4.0], [0.0, 0.0, 1.0]])


def texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 255, (h, w), dtype=np.uint8), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def start_server(tmp_path_factory, workers: int = 1, env: dict | None = None) -> ServerProcess:
    root = tmp_path_factory.mktemp("server")
    full_env = {"A2PM_CACHE_DIR": str(root / "cache"), **(env or {})}
    return ServerProcess(workers=workers, env=full_env, log_path=root / "server.log").start()


def server_fixture(workers: int = 1, env: dict | None = None):
    """A module-scoped fixture: ``start_server`` with these settings, stopped afterwards."""
    @pytest.fixture(scope="module")
    def server(tmp_path_factory):
        s = start_server(tmp_path_factory, workers=workers, env=env)
        yield s
        s.stop()
    return server


def http_fixture(timeout: float = 120):
    """A module-scoped fixture: an ``httpx.Client`` on the module's ``server``."""
    @pytest.fixture(scope="module")
    def http(server):
        with httpx.Client(base_url=server.url, timeout=timeout) as c:
            yield c
    return http
