"""Fixtures of the service tests (helpers in service_helpers.py)."""

from __future__ import annotations

import cv2
import pytest

from service_helpers import H_01, RedisServer, texture


@pytest.fixture(scope="session")
def synthetic_pair():
    """(image0, image1, H) uint8 gray 320 x 240, image1(H x) = image0(x)."""
    a = texture()
    b = cv2.warpPerspective(a, H_01, (a.shape[1], a.shape[0]))
    return a, b, H_01


@pytest.fixture(scope="session")
def ray_serve():
    """One local Ray cluster (this process's children, on loopback, 2 CPUs) with Serve's
    HTTP proxy on a free port, for every Ray-engine test of the session; its URL.
    Torn down (Serve, then Ray) when the session ends."""
    import ray
    from ray import serve

    from service.launch import free_port
    port = free_port()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             _node_ip_address="127.0.0.1")
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        yield f"http://127.0.0.1:{port}"
    finally:
        try:
            serve.shutdown()
        finally:
            ray.shutdown()


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory):
    """A real redis-server for the session (started on a free port, stopped at the end)."""
    server = RedisServer(tmp_path_factory.mktemp("redis")).start()
    yield server
    server.stop()
