"""``a2pm serve`` (registered through a2pm.cli.COMMAND_MODULES; ``a2pm bench service``,
``a2pm bench overload`` and ``a2pm bench soak``: service.bench.cli).

Importing this module is cheap: FastAPI, uvicorn and the pool are imported only
when a command runs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["register", "cmd_serve"]


def _port(text: str) -> int:
    import argparse
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {value}")
    return value


def serve(settings) -> None:
    """Run the app under uvicorn until SIGINT / SIGTERM (in-flight requests are drained)."""
    # before cv2 decodes anything: OpenCV's own refusal of huge images (our limit is checked
    # from the header first; this is the second line of defence)
    os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(max(settings.max_pixels, 1)))
    import uvicorn

    from .app import create_app
    app = create_app(settings)
    print(f"a2pm: serving on http://{settings.host}:{settings.port} with {settings.workers} "
          f"worker(s); cache {settings.resolved_cache_dir()}", file=sys.stderr, flush=True)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                timeout_graceful_shutdown=int(settings.drain_s) or None, access_log=False)


def cmd_serve(args) -> int:
    from pydantic import ValidationError

    from a2pm.errors import ConfigError

    from .settings import Settings
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                   ("workers", args.workers), ("engine", args.engine),
                                   ("ray_address", args.address),
                                   ("ray_min_replicas", args.replicas),
                                   ("ray_max_replicas", args.replicas)) if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        e = exc.errors()[0]
        name = ".".join(str(p) for p in e["loc"])
        raise ConfigError(f"setting {name} (A2PM_{name.upper()}): {e['msg']}", field=name) from None
    from a2pm.point_matchers import available_matchers
    for name in ("matcher", "warmup_matcher"):
        value = getattr(settings, name)
        if value is not None and value not in available_matchers():
            raise ConfigError(f"setting {name} (A2PM_{name.upper()}): unknown matcher {value!r}; "
                              f"allowed: {', '.join(available_matchers())}", field=name)
    from .auth import KeyRing
    KeyRing(settings.api_key, settings.api_keys_file)  # a bad keys file stops here, named
    if settings.engine == "ray":
        if settings.ray_max_replicas < settings.ray_min_replicas:
            raise ConfigError("setting ray_max_replicas (A2PM_RAY_MAX_REPLICAS) is less than "
                              "ray_min_replicas", field="ray_max_replicas")
        try:
            from .ray.run import serve_ray
        except ImportError as exc:
            raise ConfigError(f"--engine ray needs Ray Serve: pip install 'a2pm[ray]' ({exc})",
                              field="engine") from None
        serve_ray(settings)
        return 0
    serve(settings)
    return 0


def register(commands, bench) -> None:
    from a2pm.eval.cli import positive_int
    p = commands.add_parser("serve", help="run the HTTP service (settings also from A2PM_* variables)")
    p.add_argument("--host", default=None, help="address to listen on (default 127.0.0.1, A2PM_HOST)")
    p.add_argument("--port", type=_port, default=None, help="port (default 8000, A2PM_PORT)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes (default: the number of cores, A2PM_WORKERS)")
    p.add_argument("--engine", choices=("embedded", "ray"), default=None,
                   help="embedded: worker processes here (default); ray: Ray Serve replicas "
                        "(A2PM_ENGINE; docs/deploy.md)")
    p.add_argument("--address", default=None,
                   help="engine ray: the cluster (auto, ray://host:10001; default: start a "
                        "local one; A2PM_RAY_ADDRESS)")
    p.add_argument("--replicas", type=positive_int, default=None,
                   help="engine ray: matcher replicas (fixed; autoscaling: "
                        "A2PM_RAY_MIN_REPLICAS < A2PM_RAY_MAX_REPLICAS)")
    p.set_defaults(func=cmd_serve)
    keys = commands.add_parser("keys", help="API keys with scopes (A2PM_API_KEYS_FILE)")
    sub = keys.add_subparsers(dest="keys", required=True)
    new = sub.add_parser("new", help="make a random key: its hashed line appended to FILE, "
                                     "the key printed once")
    new.add_argument("--scope", required=True, choices=("match", "admin"),
                     help="match: match, images, localize, info, read maps; admin: also "
                          "upload, delete and roll back maps")
    new.add_argument("--file", required=True, help="the keys file the service reads")
    new.set_defaults(func=cmd_keys_new)


def cmd_keys_new(args) -> int:
    """Append a new key's line to the keys file (created 0600) and print the key."""
    from .auth import new_key_line, parse_keys
    key, line = new_key_line(args.scope)
    path = Path(args.file)
    if path.exists():
        parse_keys(path.read_text(encoding="utf-8"), str(path))  # never append to a bad file
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    with os.fdopen(fd, "a", encoding="utf-8") as f:
        f.write(line + "\n")
    print(key)
    return 0
