"""``a2pm serve --engine ray``: deploy the a2pm application on a Ray cluster and serve it.

``--address auto`` (or ``A2PM_RAY_ADDRESS``) joins the cluster this machine belongs to
(``ray start --head`` / KubeRay), ``ray://host:10001`` goes through Ray Client, and no
address starts a local cluster (this process's children, stopped when it exits).  Serve's
HTTP proxy listens on ``--host`` / ``--port``; the application is named ``a2pm`` at ``/``.
The command returns on SIGINT / SIGTERM, after deleting the application (in-flight
requests get ``drain_s``); a local cluster is shut down with it.
"""

from __future__ import annotations

import signal
import sys
import threading

from ..settings import Settings

__all__ = ["serve_ray", "connect"]


def connect(settings: Settings) -> bool:
    """``ray.init`` for these settings; True when it started a local cluster."""
    import ray
    if ray.is_initialized():
        return False
    address = settings.ray_address
    local = not address
    # a local cluster: no dashboard (its processes would take a share of small machines),
    # on loopback unless the HTTP proxy listens beyond it
    local_opts = {"include_dashboard": False,
                  "_node_ip_address": "127.0.0.1" if settings.host in ("127.0.0.1", "localhost")
                  else None} if local else {}
    ray.init(address=address, log_to_driver=False,
             **{k: v for k, v in local_opts.items() if v is not None})
    return local


def serve_ray(settings: Settings, wait: bool = True) -> None:
    from ray import serve

    from .deployments import APP_NAME, application
    local = connect(settings)
    serve.start(http_options={"host": settings.host, "port": settings.port})
    serve.run(application(settings), name=APP_NAME, route_prefix="/")
    print(f"a2pm: serving on http://{settings.host}:{settings.port} with Ray Serve "
          f"({'a local cluster' if local else settings.ray_address}), "
          f"{settings.ray_min_replicas}..{settings.ray_max_replicas} matcher replica(s)",
          file=sys.stderr, flush=True)
    if not wait:
        return
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        stop.wait()
    finally:
        shutdown(local)


def shutdown(local: bool) -> None:
    import ray
    from ray import serve

    from .deployments import APP_NAME
    try:
        serve.delete(APP_NAME)
        if local:
            serve.shutdown()
    finally:
        if local:
            ray.shutdown()
