"""``a2pm bench service --cold``: never-seen pairs through a real server with its defaults.

A localization query, the first pair of an SfM job: images the service has never seen, so
every per-image product (segmentation, area graph, DMESA's dense maps, the matcher's
features) is computed in the request.  Steps, on pairs of one set that share no image
(each measured pair is new to the server):

1. ``a2pm serve`` with the default settings (``--workers``: the cores) and the area,
   matcher and size asked, a fresh cache: each pair once (``cold``), then again
   (``warm``: everything cached).
2. The same with ``A2PM_PREPARE_SPLIT=0`` (one worker prepares both images: the
   behaviour before :mod:`service.prepare_split`), a fresh cache: ``cold_unsplit``.
3. The same pairs with ``area="none"`` on a third server, a fresh cache: ``plain``
   (never-seen too: its features are computed in the request).

Keys: ``cold_seconds_per_pair``, ``warm_seconds_per_pair``, ``plain_seconds_per_pair``
(medians), ``cold_unsplit_seconds_per_pair``, ``cold_over_plain``, ``split_speedup``
(unsplit / split), ``per_pair`` (every latency, the jobs' workers and the split
decision), and the keys of ``a2pm bench service`` that apply (``cold_s``, ``warm_s``,
``warm_over_cold``, ``startup_s``).  Latency is the caller's: upload, decode, queue,
work, JSON.
"""

from __future__ import annotations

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
            "jobs": [{k: j.get(k) for k in ("job", "worker", "worker_pid", "queue", "seconds")}
                     for j in body.get("jobs", [])],
            "timings": {k: round(v, 4) for k, v in body["timings"].items()}}


def _serve(blobs, env: dict, workers: int, log_path: Path, options: dict | None,
           warm: bool) -> dict:
    import httpx

    from ..launch import ServerProcess
    t0 = time.perf_counter()
    with ServerProcess(workers=workers, env=env, log_path=log_path) as server:
        startup = time.perf_counter() - t0
        with httpx.Client(base_url=server.url, timeout=900) as http:
            cold = [_post(http, a, b, options) for a, b in blobs]
            again = [_post(http, a, b, options) for a, b in blobs] if warm else []
    return {"startup_s": startup, "cold": cold, "warm": again}


def _median(runs: list[dict]) -> float:
    return float(np.median([r["seconds"] for r in runs]))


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
    with tempfile.TemporaryDirectory(prefix="a2pm-bench-cold-") as scratch:
        root = Path(scratch)
        env = {"A2PM_AREA": area, "A2PM_MATCHER": matcher, "A2PM_SIZE": str(size)}
        runs = {}
        for name, extra, options, warm in (
                ("split", {}, None, True),
                ("unsplit", {"A2PM_PREPARE_SPLIT": "0"}, None, False),
                ("plain", {}, {"area": "none"}, True)):
            runs[name] = _serve(blobs, {**env, **extra, "A2PM_CACHE_DIR": str(root / name)},
                                workers, root / f"{name}.log", options, warm)
    split, unsplit, plain = runs["split"], runs["unsplit"], runs["plain"]
    out.update(cold_seconds_per_pair=_median(split["cold"]),
               warm_seconds_per_pair=_median(split["warm"]),
               plain_seconds_per_pair=_median(plain["cold"]),
               plain_warm_seconds_per_pair=_median(plain["warm"]),
               cold_unsplit_seconds_per_pair=_median(unsplit["cold"]))
    out["cold_over_plain"] = out["cold_seconds_per_pair"] / out["plain_seconds_per_pair"]
    out["cold_unsplit_over_plain"] = (out["cold_unsplit_seconds_per_pair"]
                                      / out["plain_seconds_per_pair"])
    out["split_speedup"] = out["cold_unsplit_seconds_per_pair"] / out["cold_seconds_per_pair"]
    out["warm_over_plain_warm"] = (out["warm_seconds_per_pair"]
                                   / out["plain_warm_seconds_per_pair"])
    # the keys of a2pm bench service that apply
    out.update(startup_s=split["startup_s"], cold_s=out["cold_seconds_per_pair"],
               warm_s=out["warm_seconds_per_pair"])
    out["warm_over_cold"] = out["warm_s"] / out["cold_s"]
    out["per_pair"] = {name: {"cold": r["cold"], "warm": r["warm"]} for name, r in runs.items()}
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
