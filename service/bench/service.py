"""``a2pm bench service``: the service's latency and throughput against the in-process pipeline.

Steps, on the pairs of one set (default ``../shared/data/rgbd``, its first pairs):

1. ``a2pm serve`` starts as a child process with a fresh cache directory and the
   default settings (or the ``--area/--matcher/--size`` given), ``--workers`` workers.
2. Cold against warm: each of the first pairs is sent once with empty caches
   (segmentations and descriptor maps computed), then again (cached);
   ``warm_over_cold`` = median warm latency / median cold latency.
3. Latency and throughput at concurrency 1, 2 and 4 on warm pairs: p50, p95 (s)
   and requests per second (``by_concurrency``).  The top-level ``p50_s`` and
   ``p95_s`` are those at concurrency 1; ``throughput_rps`` is the best of the three.
   With more than one worker, a one-worker service on the same (warm) cache gets the same
   load at concurrency = workers: ``workers_scaling`` = throughput of N workers / of one.
4. The services are stopped and the same warm pairs are matched in this process by
   one :class:`a2pm.pipeline.Pipeline` with the torch threads of one worker;
   ``overhead_ratio`` = service p50 at concurrency 1 / in-process median.

Latency is measured by the caller: upload of both files, decode, queue, work, JSON.

With ``--engine ray --replicas 1,2`` (:func:`bench_service_ray`) steps 2 and 3 run for
``a2pm serve --engine ray --replicas N`` (each a local Ray cluster) and for the embedded
pool with one worker, in one run: Ray Serve's overhead and its scaling with replicas.
"""

from __future__ import annotations

import json
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["bench_service", "bench_service_ray", "print_report"]


def _pairs(data: str | None, n: int) -> list[tuple[Path, Path]]:
    root = Path(data) if data else Path(__file__).resolve().parents[3] / "shared" / "data" / "rgbd"
    from a2pm.errors import DataError
    manifest = root / "pairs.jsonl"
    if not manifest.is_file():
        raise DataError(f"no pairs.jsonl in {root}", field="data")
    rows = [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]
    return [(root / r["image0"], root / r["image1"]) for r in rows[:n]]


def _stats(latencies: list[float], wall: float) -> dict:
    lat = np.asarray(latencies)
    return {"p50_s": float(np.percentile(lat, 50)), "p95_s": float(np.percentile(lat, 95)),
            "throughput_rps": len(lat) / wall if wall > 0 else 0.0, "n": int(len(lat))}


def _post(http, blobs, i: int) -> float:
    a, b = blobs[i % len(blobs)]
    t0 = time.perf_counter()
    r = http.post("/v1/match", files={"image0": ("a", a), "image1": ("b", b)})
    dt = time.perf_counter() - t0
    if r.status_code != 200:
        raise RuntimeError(f"the service answered {r.status_code}: {r.text[:300]}")
    return dt


def _load(http, blobs, requests: int, concurrency: int) -> dict:
    with ThreadPoolExecutor(concurrency) as ex:
        t0 = time.perf_counter()
        lat = list(ex.map(lambda i: _post(http, blobs, i), range(requests)))
        return _stats(lat, time.perf_counter() - t0)


def _measure(server_args: dict, blobs, requests: int) -> dict:
    """Start-up, cold / warm latency and load at concurrency 1, 2, 4 of one served app."""
    import httpx

    from ..launch import ServerProcess
    out: dict = {}
    t_start = time.perf_counter()
    with ServerProcess(**server_args) as server:
        out["startup_s"] = time.perf_counter() - t_start
        with httpx.Client(base_url=server.url, timeout=600) as http:
            cold = [_post(http, blobs, i) for i in range(len(blobs))]
            warm = [_post(http, blobs, i) for i in range(len(blobs))]
            out["cold_s"], out["warm_s"] = float(np.median(cold)), float(np.median(warm))
            out["warm_over_cold"] = out["warm_s"] / out["cold_s"]
            by = out["by_concurrency"] = {str(c): _load(http, blobs, requests, c)
                                          for c in (1, 2, 4)}
    out["p50_s"], out["p95_s"] = by["1"]["p50_s"], by["1"]["p95_s"]
    out["throughput_rps"] = max(v["throughput_rps"] for v in by.values())
    out["throughput_ratio_2_over_1"] = by["2"]["throughput_rps"] / by["1"]["throughput_rps"]
    return out


def _setup(data, area, matcher, size, n_pairs, requests):
    from ..settings import Settings
    defaults = Settings()
    area, matcher, size = area or defaults.area, matcher or defaults.matcher, size or defaults.size
    pairs = _pairs(data, n_pairs)
    blobs = [(a.read_bytes(), b.read_bytes()) for a, b in pairs]
    scratch = tempfile.TemporaryDirectory(prefix="a2pm-bench-service-")
    env = {"A2PM_AREA": area, "A2PM_MATCHER": matcher, "A2PM_SIZE": str(size),
           "A2PM_QUEUE_SIZE": "64"}
    head = {"area": area, "matcher": matcher, "size": size, "n_pairs": len(pairs),
            "requests_per_concurrency": requests}
    return pairs, blobs, scratch, env, head


def bench_service(data: str | None = None, requests: int = 8, workers: int | None = None,
                  area: str | None = None, matcher: str | None = None, size: int | None = None,
                  n_pairs: int = 2) -> dict:
    from ..settings import Settings

    workers = workers or Settings().workers
    pairs, blobs, scratch, env, head = _setup(data, area, matcher, size, n_pairs, requests)
    area, matcher, size = head["area"], head["matcher"], head["size"]
    env["A2PM_CACHE_DIR"] = str(Path(scratch.name) / "cache")
    out: dict = {"engine": "embedded", "workers": workers, **head}
    out.update(_measure({"workers": workers, "env": env,
                         "log_path": Path(scratch.name) / "server.log"}, blobs, requests))
    by = out["by_concurrency"]
    if workers > 1:  # the same load on a one-worker service (all cores to its one worker)
        import httpx

        from ..launch import ServerProcess
        with ServerProcess(workers=1, env=env, log_path=Path(scratch.name) / "server1.log") as one:
            with httpx.Client(base_url=one.url, timeout=600) as http:
                for i in range(len(blobs)):  # its memory tier warm too
                    _post(http, blobs, i)
                out["one_worker"] = _load(http, blobs, requests, workers)
        out["workers_scaling"] = (by[str(min(workers, 4))]["throughput_rps"]
                                  / out["one_worker"]["throughput_rps"]) if workers in (2, 4) else None

    # in-process: the same warm pairs, one pipeline, the torch threads of one worker
    import torch

    from a2pm.cache import Cache
    from a2pm.image_io import read_image
    from a2pm.pipeline import Pipeline
    threads = Settings(workers=workers).torch_threads()
    torch.set_num_threads(threads)
    pipeline = Pipeline(cache=Cache(Path(scratch.name) / "inproc"))
    images = [(read_image(a), read_image(b)) for a, b in pairs]
    for a, b in images:  # warm: models loaded, caches filled
        pipeline.match(a, b, area=area, matcher=matcher, size=size)
    inproc = []
    for i in range(max(requests // 2, len(images))):
        a, b = images[i % len(images)]
        t0 = time.perf_counter()
        pipeline.match(a, b, area=area, matcher=matcher, size=size)
        inproc.append(time.perf_counter() - t0)
    pipeline.cache.close()
    out["inprocess_s"] = float(np.median(inproc))
    out["inprocess_threads"] = threads
    out["overhead_ratio"] = out["p50_s"] / out["inprocess_s"]
    scratch.cleanup()
    return out


def bench_service_ray(data: str | None = None, requests: int = 8,
                      replicas: tuple[int, ...] = (1, 2), area: str | None = None,
                      matcher: str | None = None, size: int | None = None,
                      n_pairs: int = 2) -> dict:
    """``a2pm bench service --engine ray --replicas 1,2``: the measurements of
    :func:`bench_service` for ``a2pm serve --engine ray --replicas N`` (a local Ray
    cluster each, the cores shared out: ``ray_replica_cpus`` = cores / N), and for the
    embedded pool with one worker on the same pairs in the same run.

    The top level is the run with ``replicas[0]`` replicas in :func:`bench_service`'s
    shape plus ``engine``; ``by_replicas`` has every run, ``embedded`` the pool's;
    ``ray_over_embedded`` = Ray's p50 at concurrency 1 with one replica / the pool's
    with one worker (target <= 1.15), ``throughput_c4`` the requests per second at
    concurrency 4 by replicas, ``replicas_scaling`` = the last / the first."""
    from ..settings import default_workers
    pairs, blobs, scratch, env, head = _setup(data, area, matcher, size, n_pairs, requests)
    cores = default_workers()
    root = Path(scratch.name)
    embedded = _measure({"workers": 1, "env": {**env, "A2PM_CACHE_DIR": str(root / "c-emb")},
                         "log_path": root / "embedded.log"}, blobs, requests)
    runs = {}
    for n in replicas:
        renv = {**env, "A2PM_CACHE_DIR": str(root / f"c-ray{n}"),
                "A2PM_RAY_REPLICA_CPUS": str(max(1, cores // n))}
        runs[str(n)] = _measure({"workers": 1, "env": renv, "log_path": root / f"ray{n}.log",
                                 "args": ["--engine", "ray", "--replicas", str(n)]},
                                blobs, requests)
    first = runs[str(replicas[0])]
    out = {"engine": "ray", "replicas": list(replicas), "workers": replicas[0], **head,
           **first, "cores": cores, "by_replicas": runs, "embedded": embedded}
    out["ray_over_embedded"] = runs[str(min(replicas))]["p50_s"] / embedded["p50_s"]
    out["throughput_c4"] = {n: r["by_concurrency"]["4"]["throughput_rps"] for n, r in runs.items()}
    out["throughput_c4_embedded"] = embedded["by_concurrency"]["4"]["throughput_rps"]
    out["replicas_scaling"] = (out["throughput_c4"][str(replicas[-1])]
                               / out["throughput_c4"][str(replicas[0])])
    scratch.cleanup()
    return out


def print_report(out: dict) -> None:
    if out.get("engine") == "ray":
        return print_ray_report(out)
    from a2pm.eval.report import format_table
    rows = [[c, v["n"], v["p50_s"], v["p95_s"], v["throughput_rps"]]
            for c, v in out["by_concurrency"].items()]
    print(f"service: {out['workers']} workers, area {out['area']}, matcher {out['matcher']}, "
          f"size {out['size']}, {out['n_pairs']} pairs (start-up {out['startup_s']:.1f} s)")
    print(format_table(["concurrency", "requests", "p50 s", "p95 s", "req/s"], rows))
    print(f"\ncold {out['cold_s']:.2f} s, warm {out['warm_s']:.2f} s: warm / cold = "
          f"{out['warm_over_cold']:.2f}")
    print(f"warm request p50 {out['p50_s']:.2f} s vs in-process {out['inprocess_s']:.2f} s "
          f"({out['inprocess_threads']} torch thread(s)): overhead ratio {out['overhead_ratio']:.3f} "
          f"(target <= 1.1)")
    print(f"throughput at concurrency 2 / 1 = {out['throughput_ratio_2_over_1']:.2f}")
    if out.get("one_worker"):
        print(f"one-worker service at concurrency {out['workers']}: "
              f"{out['one_worker']['throughput_rps']:.3f} req/s; {out['workers']} workers / 1 worker = "
              + (f"{out['workers_scaling']:.2f}" if out.get("workers_scaling") else "n/a")
              + " (target >= 1.7 with 2 workers)")


def print_ray_report(out: dict) -> None:
    from a2pm.eval.report import format_table
    rows = []
    for name, run in [("embedded 1 worker", out["embedded"])] + [
            (f"ray {n} replica(s)", r) for n, r in out["by_replicas"].items()]:
        for c, v in run["by_concurrency"].items():
            rows.append([name, c, v["n"], v["p50_s"], v["p95_s"], v["throughput_rps"]])
    print(f"service: area {out['area']}, matcher {out['matcher']}, size {out['size']}, "
          f"{out['n_pairs']} pairs, {out['cores']} cores")
    print(format_table(["engine", "concurrency", "requests", "p50 s", "p95 s", "req/s"], rows))
    print(f"\nRay Serve p50 at concurrency 1, one replica / embedded pool, one worker: "
          f"{out['ray_over_embedded']:.3f} (target <= 1.15)")
    print("throughput at concurrency 4: " + ", ".join(
        f"{n} replica(s) {v:.3f} req/s" for n, v in out["throughput_c4"].items())
          + f"; embedded {out['throughput_c4_embedded']:.3f} req/s; scaling "
          f"{out['replicas_scaling']:.2f}")
