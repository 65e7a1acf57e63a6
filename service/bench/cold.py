"""``a2pm bench service --cold``: never-seen pairs through a real server with its defaults.

A localization query, the first pair of an SfM job: images the service has never seen, so
every per-image product (segmentation, area graph, DMESA's dense maps, the matcher's
features) is computed in the request.  Steps, on pairs of one set that share no image
(each measured pair is new to the server):

Three servers run side by side, each with the default settings (``--workers``: the
cores), the matcher and size asked and a fresh cache, and take the pairs in turn (pair
1 on each, then pair 2 on each, ...: one request at a time, so that a machine whose load
changes weighs on all three alike):

1. ``split``: the area asked; each pair once (``cold``), and after all of them again
   (``warm``: everything cached).
2. ``unsplit``: the same with ``A2PM_PREPARE_SPLIT=0`` (one worker prepares both
   images: the behaviour before :mod:`service.prepare_split`): ``cold_unsplit``.
3. ``plain``: ``area="none"`` (never seen either: its features are computed in the
   request), then warm.
4. ``sift``: ``area="none"`` with ``matcher="sift"``, what a user would pick instead
   (``sift_seconds_per_pair``, ``cold_over_sift``).

Each server's stages (the answers' ``timings``: decode, queue, prepare, segmentation,
point matching, ...) are kept as medians per pass (``stages``) and printed.

Keys: ``cold_seconds_per_pair``, ``warm_seconds_per_pair``, ``plain_seconds_per_pair``
(medians), ``cold_unsplit_seconds_per_pair``, ``cold_over_plain``, ``split_speedup``
(unsplit / split); the same from the jobs' CPU seconds on the critical path (the longer
prepare job's plus the match job's: what a machine with a free core per worker would
take, where the wall clock of a shared machine says little): ``cold_cpu_seconds_per_pair``,
``cold_unsplit_cpu_seconds_per_pair``, ``plain_cpu_seconds_per_pair``,
``cpu_cold_over_plain``, ``cpu_split_speedup``; ``per_pair`` (every latency, the jobs' workers and the split
decision), and the keys of ``a2pm bench service`` that apply (``cold_s``, ``warm_s``,
``warm_over_cold``, ``startup_s``).  Latency is the caller's: upload, decode, queue,
work, JSON.
"""

from __future__ import annotations

import contextlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["bench_service_cold", "disjoint_pairs", "print_cold_report"]


def disjoint_pairs(data: str | None, n: int) -> list[tuple[Path, Path]]:
    """The first ``n`` pairs of the set's pairs.jsonl of which no image is in an earlier one."""
    from .service import _pairs
    chosen, used = [], set()
    for a, b in _pairs(data, 10 ** 6):
        if a in used or b in used or a == b:
            continue
        chosen.append((a, b))
        used |= {a, b}
        if len(chosen) == n:
            break
    return chosen


def _post(http, blob0: bytes, blob1: bytes, options: dict | None = None) -> dict:
    t0 = time.perf_counter()
    r = http.post("/v1/match", files={"image0": ("a", blob0), "image1": ("b", blob1)},
                  data={"options": json.dumps(options)} if options else None)
    seconds = time.perf_counter() - t0
    if r.status_code != 200:
        raise RuntimeError(f"the service answered {r.status_code}: {r.text[:300]}")
    body = r.json()
    return {"seconds": seconds, "prepare": body.get("prepare"),
            "jobs": [{k: j.get(k) for k in ("job", "worker", "worker_pid", "queue", "seconds",
                                                   "cpu", "stages", "threads")}
                     for j in body.get("jobs", [])],
            "timings": {k: round(v, 4) for k, v in body["timings"].items()}}


def _servers(stack, root: Path, env: dict, workers: int) -> dict:
    from ..launch import ServerProcess
    extra = {"split": {}, "unsplit": {"A2PM_PREPARE_SPLIT": "0"}, "plain": {"A2PM_AREA": "none"},
             "sift": {"A2PM_AREA": "none", "A2PM_MATCHER": "sift"}}
    # the SIFT server on one worker: a plain request is one match job on one worker either
    # way, and its models are not loaded twice beside the three others' (memory)
    servers = {name: ServerProcess(workers=1 if name == "sift" else workers,
                                   log_path=root / f"{name}.log",
                                   env={**env, **more, "A2PM_CACHE_DIR": str(root / name)})
               for name, more in extra.items()}
    t0 = time.perf_counter()
    for server in servers.values():
        stack.callback(server.stop)
        server.start()
    return {"servers": servers, "startup_s": time.perf_counter() - t0}


def _median(runs: list[dict]) -> float:
    return float(np.median([r["seconds"] for r in runs]))


def _critical_cpu(run: dict) -> float:
    """CPU seconds on a request's critical path: the longer prepare job's and the match
    job's (what it would take with a free core per worker, less the transfers)."""
    prep = [j["cpu"] or 0.0 for j in run["jobs"] if j["job"].startswith("prepare")]
    match = [j["cpu"] or 0.0 for j in run["jobs"] if j["job"] == "match"]
    return (max(prep) if prep else 0.0) + sum(match)


def _median_stages(runs: list[dict]) -> dict:
    """Each stage's median seconds over ``runs`` (the answers' ``timings``; a stage a run
    lacks counts 0 there)."""
    names = dict.fromkeys(k for r in runs for k in r["timings"])
    return {k: float(np.median([r["timings"].get(k, 0.0) for r in runs])) for k in names}


def _median_cpu(runs: list[dict]) -> float:
    return float(np.median([_critical_cpu(r) for r in runs]))


def bench_service_cold(data: str | None = None, workers: int | None = None,
                       area: str | None = None, matcher: str | None = None,
                       size: int | None = None, n_pairs: int = 3) -> dict:
    from ..settings import Settings
    defaults = Settings()
    workers = workers or defaults.workers
    area = area or ("dmesa" if defaults.area == "none" else defaults.area)
    matcher, size = matcher or defaults.matcher, size or defaults.size
    pairs = disjoint_pairs(data, n_pairs)
    blobs = [(a.read_bytes(), b.read_bytes()) for a, b in pairs]
    out: dict = {"engine": "embedded", "workers": workers, "area": area, "matcher": matcher,
                 "size": size, "n_pairs": len(pairs), "pairs": [[a.name, b.name] for a, b in pairs]}
    import httpx
    runs = {name: {"cold": [], "warm": []} for name in ("split", "unsplit", "plain", "sift")}
    with tempfile.TemporaryDirectory(prefix="a2pm-bench-cold-") as scratch, \
            contextlib.ExitStack() as stack:
        env = {"A2PM_AREA": area, "A2PM_MATCHER": matcher, "A2PM_SIZE": str(size)}
        up = _servers(stack, Path(scratch), env, workers)
        clients = {name: stack.enter_context(httpx.Client(base_url=server.url, timeout=900))
                   for name, server in up["servers"].items()}
        for passes in ("cold", "warm"):
            for a, b in blobs:
                for name, http in clients.items():
                    if passes == "cold" or name != "unsplit":
                        runs[name][passes].append(_post(http, a, b))
    split, unsplit, plain = runs["split"], runs["unsplit"], runs["plain"]
    out.update(cold_seconds_per_pair=_median(split["cold"]),
               warm_seconds_per_pair=_median(split["warm"]),
               plain_seconds_per_pair=_median(plain["cold"]),
               plain_warm_seconds_per_pair=_median(plain["warm"]),
               cold_unsplit_seconds_per_pair=_median(unsplit["cold"]))
    out.update(cold_cpu_seconds_per_pair=_median_cpu(split["cold"]),
               cold_unsplit_cpu_seconds_per_pair=_median_cpu(unsplit["cold"]),
               plain_cpu_seconds_per_pair=_median_cpu(plain["cold"]))
    out["cpu_cold_over_plain"] = (out["cold_cpu_seconds_per_pair"]
                                  / out["plain_cpu_seconds_per_pair"])
    out["cpu_split_speedup"] = (out["cold_unsplit_cpu_seconds_per_pair"]
                                / out["cold_cpu_seconds_per_pair"])
    out["cold_over_plain"] = out["cold_seconds_per_pair"] / out["plain_seconds_per_pair"]
    out["cold_unsplit_over_plain"] = (out["cold_unsplit_seconds_per_pair"]
                                      / out["plain_seconds_per_pair"])
    out["split_speedup"] = out["cold_unsplit_seconds_per_pair"] / out["cold_seconds_per_pair"]
    out["warm_over_plain_warm"] = (out["warm_seconds_per_pair"]
                                   / out["plain_warm_seconds_per_pair"])
    out["sift_seconds_per_pair"] = _median(runs["sift"]["cold"])
    out["cold_over_sift"] = out["cold_seconds_per_pair"] / out["sift_seconds_per_pair"]
    out["stages"] = {name: {passes: _median_stages(r[passes]) for passes in ("cold", "warm")
                            if r[passes]} for name, r in runs.items()}
    # the keys of a2pm bench service that apply
    out.update(startup_s=up["startup_s"], cold_s=out["cold_seconds_per_pair"],
               warm_s=out["warm_seconds_per_pair"])
    out["warm_over_cold"] = out["warm_s"] / out["cold_s"]
    out["per_pair"] = runs
    return out


def print_cold_report(out: dict) -> None:
    from a2pm.eval.report import format_table
    rows = []
    for name, r in out["per_pair"].items():
        for i, run in enumerate(r["cold"]):
            rows.append([name, i, "cold", run["seconds"], run["prepare"]])
        for i, run in enumerate(r["warm"]):
            rows.append([name, i, "warm", run["seconds"], run["prepare"]])
    print(f"never-seen pairs: {out['workers']} workers, area {out['area']}, matcher "
          f"{out['matcher']}, size {out['size']}, {out['n_pairs']} pairs")
    print(format_table(["server", "pair", "pass", "seconds", "prepare"], rows))
    print(f"\ncold {out['cold_seconds_per_pair']:.2f} s a pair (one worker preparing both: "
          f"{out['cold_unsplit_seconds_per_pair']:.2f} s, x{out['split_speedup']:.2f}), warm "
          f"{out['warm_seconds_per_pair']:.2f} s, plain never-seen "
          f"{out['plain_seconds_per_pair']:.2f} s: cold / plain = {out['cold_over_plain']:.2f} "
          f"(target <= 3), unsplit / plain = {out['cold_unsplit_over_plain']:.2f}")
    print(f"CPU seconds on the critical path (longer prepare job + match job): cold "
          f"{out['cold_cpu_seconds_per_pair']:.2f} s, unsplit "
          f"{out['cold_unsplit_cpu_seconds_per_pair']:.2f} s (x{out['cpu_split_speedup']:.2f}), "
          f"plain {out['plain_cpu_seconds_per_pair']:.2f} s: cold / plain = "
          f"{out['cpu_cold_over_plain']:.2f}")
    print(f"plain SIFT never-seen {out['sift_seconds_per_pair']:.2f} s: cold / SIFT = "
          f"{out['cold_over_sift']:.2f} (target <= 3)")
    columns = [(name, passes) for name, by in out["stages"].items() for passes in by]
    stages = dict.fromkeys(k for name, passes in columns for k in out["stages"][name][passes])
    print()
    print(format_table(["stage s (median)"] + [f"{n} {p}" for n, p in columns],
                       [[k] + [out["stages"][n][p].get(k, 0.0) for n, p in columns]
                        for k in stages]))
