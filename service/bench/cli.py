"""``a2pm bench service``, ``a2pm bench overload`` and ``a2pm bench soak``: the service's
benchmarks on the command line (registered through a2pm.cli.COMMAND_MODULES).

Importing this module is cheap: the benchmarks (:mod:`.service`, :mod:`.stress`), httpx
and the server they start are imported only when a command runs.
"""

from __future__ import annotations

import json

__all__ = ["register"]


def register(commands, bench) -> None:
    from a2pm.eval.cli import positive_int
    b = bench.add_parser("service", help="latency and throughput of the service against the "
                                         "in-process pipeline")
    b.add_argument("--data", default=None, help="a set with pairs.jsonl (default: ../shared/data/rgbd)")
    b.add_argument("--requests", type=positive_int, default=8, help="timed requests per concurrency")
    b.add_argument("--workers", type=positive_int, default=None,
                   help="workers of the served app (default: the number of cores)")
    b.add_argument("--area", default=None, help="default: the service's default (auto)")
    b.add_argument("--matcher", default=None, help="default: the service's default (aliked_lightglue)")
    b.add_argument("--size", type=positive_int, default=None, help="default: the service's (640)")
    b.add_argument("--engine", choices=("embedded", "ray"), default="embedded",
                   help="ray: Ray Serve at each --replicas against the embedded pool (1 worker)")
    b.add_argument("--replicas", type=_replica_list, default=(1, 2),
                   help="engine ray: matcher replica counts, comma-separated (default 1,2)")
    b.add_argument("--cold", action="store_true",
                   help="never-seen pairs (no image shared between them) through a server with "
                        "its defaults: cold / warm / plain seconds a pair, and the cold pairs "
                        "with A2PM_PREPARE_SPLIT=0 (area default dmesa)")
    b.add_argument("--pairs", type=positive_int, default=3, help="--cold: pairs measured")
    b.add_argument("--json", metavar="OUT")
    b.set_defaults(func=cmd_bench_service)
    _register_stress(bench)


def cmd_bench_service(args) -> int:
    from .service import bench_service, bench_service_ray, print_report
    if args.cold:
        from a2pm.errors import ConfigError

        from .cold import bench_service_cold, print_cold_report
        if args.engine != "embedded":
            raise ConfigError("--cold measures the embedded pool; drop --engine ray",
                              field="engine")
        out = bench_service_cold(data=args.data, workers=args.workers, area=args.area,
                                 matcher=args.matcher, size=args.size, n_pairs=args.pairs)
        print_report = print_cold_report
    elif args.engine == "ray":
        out = bench_service_ray(data=args.data, requests=args.requests, replicas=args.replicas,
                                area=args.area, matcher=args.matcher, size=args.size)
    else:
        out = bench_service(data=args.data, requests=args.requests, workers=args.workers,
                            area=args.area, matcher=args.matcher, size=args.size)
    print_report(out)
    if args.json:
        from a2pm.atomic import write_json_atomic
        write_json_atomic(args.json, out)
    return 0


def _write(out: dict, path: str | None) -> None:
    print(json.dumps({k: v for k, v in out.items() if k not in ("by_kind", "rss_start", "rss_end")},
                     indent=1))
    if path:
        from a2pm.atomic import write_json_atomic
        write_json_atomic(path, out)


def cmd_bench_overload(args) -> int:
    from .stress import bench_overload
    out = bench_overload(data=args.data, requests=args.requests, workers=args.workers,
                         queue_size=args.queue_size)
    _write(out, args.json)
    return 0


def cmd_bench_soak(args) -> int:
    from .stress import bench_soak
    out = bench_soak(minutes=args.minutes, rate=args.rate, workers=args.workers,
                     kill_every_s=args.kill_every, good_share=args.good_share, data=args.data,
                     seed=args.seed)
    _write(out, args.json)
    return 0 if out["ok"] else 1


def _replica_list(text: str) -> tuple[int, ...]:
    import argparse
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be positive integers separated by commas, "
                                         f"got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"must be positive integers, got {text!r}")
    return values


def _positive_float(text: str) -> float:
    import argparse
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _register_stress(bench) -> None:
    from a2pm.eval.cli import positive_int
    o = bench.add_parser("overload", help="a burst of concurrent /v1/match requests against one "
                                          "worker: how fast the refused ones are answered")
    o.add_argument("--data", default=None, help="a set with pairs.jsonl; its first pair is sent "
                                                "(default: ../shared/data/rgbd)")
    o.add_argument("--requests", type=positive_int, default=60, help="requests in the burst")
    o.add_argument("--workers", type=positive_int, default=1)
    o.add_argument("--queue-size", type=int, default=16, help="A2PM_QUEUE_SIZE of the service")
    o.add_argument("--json", metavar="OUT")
    o.set_defaults(func=cmd_bench_overload)

    s = bench.add_parser("soak", help="good and bad requests at a fixed rate for N minutes, a "
                                      "worker killed every minute; statuses, latency, restarts, RSS")
    s.add_argument("--minutes", type=_positive_float, default=10.0)
    s.add_argument("--rate", type=_positive_float, default=0.3,
                   help="requests per second (default 0.3: within what 2 workers on 2 shared "
                        "cores serve while one of them restarts)")
    s.add_argument("--good-share", type=float, default=0.4, help="share of good pairs (0..1)")
    s.add_argument("--workers", type=positive_int, default=2)
    s.add_argument("--kill-every", type=_positive_float, default=60.0,
                   help="seconds between worker kills (SIGKILL)")
    s.add_argument("--data", default=None, help="a set with pairs.jsonl (default: ../shared/data/rgbd)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", metavar="OUT")
    s.set_defaults(func=cmd_bench_soak)
