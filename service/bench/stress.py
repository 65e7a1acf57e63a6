"""``a2pm bench overload`` and ``a2pm bench soak``: the service under a burst, and for minutes with faults.

**overload**: ``a2pm serve`` with one worker and a queue of 16 (the defaults of the
issue that asked for it), area ``none``; ``--requests`` (60) ``POST /v1/match`` with
two 640x480 PNGs each are released at once from as many threads, each on a
connection opened beforehand.  Reported: the answers by status, and the latency
(from sending the request to reading the answer) of the 503s (p50, p95: the target
is p95 <= 0.1 s, since a refused request must not wait for its images to be read)
and of the 200s.

**soak**: ``a2pm serve`` with ``--workers`` workers on its defaults gets requests at a
fixed ``--rate`` for ``--minutes``: a mix of good pairs (the service's defaults and
plain matching) and bad or odd requests from :mod:`service.bench.faults` (broken and
huge-declared images, bad options, missing images, unknown ids, thin images, which
are valid).  Every ``--kill-every`` seconds one worker gets SIGKILL, the slots in turn
(so that every worker is replaced).  Reported: requests by status and by kind, p50 / p95
latency, the kills, the 502s (at most one per kill: the killed worker's request), any other
5xx, the worker restarts (``a2pm_worker_restarts_total``) and the resident memory
of every process of the service at the start (after one request of each good kind)
and at the end (after the last answer and the replacement workers are ready).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["bench_overload", "bench_soak", "process_tree_rss"]


def _default_set(data: str | None) -> Path:
    return Path(data) if data else Path(__file__).resolve().parents[3] / "shared" / "data" / "rgbd"


def _pair_files(data: str | None, n: int) -> list[tuple[Path, Path]]:
    from .service import _pairs
    return _pairs(str(_default_set(data)), n)


def _png_of(path: Path) -> bytes:
    """The file's bytes when it is a PNG, else the image re-encoded as one."""
    if path.suffix.lower() == ".png":
        return path.read_bytes()
    import cv2
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        from a2pm.errors import DataError
        raise DataError(f"cannot read {path}", field="data")
    ok, buf = cv2.imencode(".png", image)
    return buf.tobytes()


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _encoded(files: dict, data: dict | None = None) -> tuple[bytes, dict]:
    """A multipart body and its headers, built once (the timed loop only sends bytes)."""
    import httpx
    req = httpx.Request("POST", "http://127.0.0.1/", files=files, data=data or {})
    return req.read(), {"Content-Type": req.headers["Content-Type"]}


# ---------------------------------------------------------------------------- overload
def bench_overload(data: str | None = None, requests: int = 60, workers: int = 1,
                   queue_size: int = 16, env: dict | None = None) -> dict:
    import httpx

    from ..launch import ServerProcess
    (a, b), = _pair_files(data, 1)
    body, headers = _encoded({"image0": ("a.png", _png_of(a), "image/png"),
                              "image1": ("b.png", _png_of(b), "image/png")},
                             {"options": json.dumps({"area": "none"})})
    scratch = tempfile.TemporaryDirectory(prefix="a2pm-bench-overload-")
    server_env = {"A2PM_CACHE_DIR": str(Path(scratch.name) / "cache"), "A2PM_AREA": "none",
                  "A2PM_QUEUE_SIZE": str(queue_size), **(env or {})}
    barrier = threading.Barrier(requests)
    results: list[tuple[int, float, str | None]] = []
    lock = threading.Lock()

    def one(url: str) -> None:
        with httpx.Client(base_url=url, timeout=600) as http:
            http.get("/livez")  # the connection is open before the burst
            barrier.wait()
            t0 = time.perf_counter()
            r = http.post("/v1/match", content=body, headers=headers)
            dt = time.perf_counter() - t0
        with lock:
            results.append((r.status_code, dt, r.headers.get("retry-after")))

    with ServerProcess(workers=workers, env=server_env,
                       log_path=Path(scratch.name) / "server.log") as server:
        t0 = time.perf_counter()
        with ThreadPoolExecutor(requests) as ex:
            list(ex.map(lambda _: one(server.url), range(requests)))
        wall = time.perf_counter() - t0
        healthy = httpx.get(server.url + "/readyz", timeout=30).status_code == 200
    scratch.cleanup()
    lat503 = [dt for s, dt, _ in results if s == 503]
    lat200 = [dt for s, dt, _ in results if s == 200]
    return {"n_requests": len(results), "n_503": len(lat503), "n_200": len(lat200),
            "p50_503_seconds": _percentile(lat503, 50), "p95_503_seconds": _percentile(lat503, 95),
            "max_503_seconds": max(lat503) if lat503 else None,
            "p95_200_seconds": _percentile(lat200, 95),
            "statuses": {str(k): v for k, v in sorted(Counter(s for s, _, _ in results).items())},
            "retry_after_on_every_503": all(ra for s, _, ra in results if s == 503),
            "workers": workers, "queue_size": queue_size, "request_bytes": len(body),
            "wall_seconds": wall, "healthy_after": healthy}


# ---------------------------------------------------------------------------- soak
def process_tree_rss(root_pid: int) -> dict[int, dict]:
    """``{pid: {"name", "rss_bytes"}}`` of ``root_pid`` and all its descendants (Linux /proc)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
                parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    tree, frontier = {root_pid}, [root_pid]
    while frontier:
        pid = frontier.pop()
        for child, parent in parents.items():
            if parent == pid and child not in tree:
                tree.add(child)
                frontier.append(child)
    out = {}
    for pid in sorted(tree):
        try:
            fields = dict(line.split(":", 1) for line in
                          Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
        except OSError:
            continue
        out[pid] = {"name": fields.get("Name", "").strip(), "cmdline": cmd.strip(),
                    "rss_bytes": int(fields.get("VmRSS", "0 kB").split()[0]) * 1024}
    return out


def _requests_catalogue(data: str | None, seed: int) -> tuple[list[dict], list[dict]]:
    """(good, bad) request templates: ``{"kind", "files", "data", "expect"}``."""
    import cv2

    from .faults import bad_options, catalogue, expected_statuses
    pairs = _pair_files(data, 3)
    blobs = [(_png_of(a), _png_of(b)) for a, b in pairs]
    good = []
    for i, (a, b) in enumerate(blobs):
        files = {"image0": ("a.png", a, "image/png"), "image1": ("b.png", b, "image/png")}
        good.append({"kind": f"good_default_{i}", "files": files, "data": {}, "expect": {200}})
        good.append({"kind": f"good_plain_{i}", "files": files,
                     "data": {"options": json.dumps({"area": "none"})}, "expect": {200}})
    rgb = cv2.cvtColor(cv2.imread(str(pairs[0][0]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    other = ("b.png", blobs[0][1], "image/png")
    plain = json.dumps({"area": "none"})
    bad = []
    for name, blob in catalogue(rgb, seed).items():
        bad.append({"kind": f"image_{name}", "files": {"image0": ("x", blob), "image1": other},
                    "data": {"options": plain}, "expect": expected_statuses(name)})
    for name, text in bad_options().items():
        bad.append({"kind": f"options_{name}", "files": {"image0": other, "image1": other},
                    "data": {"options": text}, "expect": {422}})
    bad.append({"kind": "missing_image1", "files": {"image0": other}, "data": {},
                "expect": {400}})
    bad.append({"kind": "unknown_id", "files": {"image0": other},
                "data": {"image1_id": "0" * 64}, "expect": {404}})
    bad.append({"kind": "empty_file", "files": {"image0": ("x", b""), "image1": other},
                "data": {}, "expect": {400}})
    return good, bad


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def bench_soak(minutes: float = 10.0, rate: float = 0.3, workers: int = 2,
               kill_every_s: float = 60.0, good_share: float = 0.4, data: str | None = None,
               seed: int = 0, env: dict | None = None, max_inflight: int = 16) -> dict:
    """See the module docstring; ``rate`` in requests per second, ``good_share`` of them good."""
    import httpx

    from ..launch import ServerProcess
    rng = np.random.default_rng(seed)
    good, bad = _requests_catalogue(data, seed)
    bodies = [(t, *_encoded(t["files"], t["data"])) for t in good + bad]
    good_b, bad_b = bodies[:len(good)], bodies[len(good):]
    scratch = tempfile.TemporaryDirectory(prefix="a2pm-bench-soak-")
    server_env = {"A2PM_CACHE_DIR": str(Path(scratch.name) / "cache"), **(env or {})}
    records: list[dict] = []
    lock = threading.Lock()
    slots = threading.BoundedSemaphore(max_inflight)

    def send(http, template, body, headers, t_planned):
        try:
            t0 = time.perf_counter()
            try:
                r = http.post("/v1/match", content=body, headers=headers)
                status, text = r.status_code, r.text[:300]
            except httpx.HTTPError as exc:
                status, text = 0, f"{type(exc).__name__}: {exc}"
            rec = {"kind": template["kind"], "status": status, "seconds": time.perf_counter() - t0,
                   "at": t_planned, "expected": status in template["expect"]}
            if not rec["expected"]:
                rec["body"] = text
            with lock:
                records.append(rec)
        finally:
            slots.release()

    with ServerProcess(workers=workers, env=server_env,
                       log_path=Path(scratch.name) / "server.log") as server:
        limits = httpx.Limits(max_connections=max_inflight + 4)
        with httpx.Client(base_url=server.url, timeout=600, limits=limits) as http:
            for template, body, headers in good_b:  # prime: models and caches of each kind
                r = http.post("/v1/match", content=body, headers=headers)
                if r.status_code != 200:
                    raise RuntimeError(f"priming request {template['kind']} answered "
                                       f"{r.status_code}: {r.text[:300]}")
            rss_start = process_tree_rss(server.proc.pid)
            restarts0 = _metric(http.get("/metrics").text, "a2pm_worker_restarts_total")
            kills: list[dict] = []
            n_total = int(minutes * 60 * rate)
            t_start = time.monotonic()
            next_kill = t_start + kill_every_s
            skipped = 0
            with ThreadPoolExecutor(max_inflight) as ex:
                for i in range(n_total):
                    t_planned = t_start + i / rate
                    while True:
                        now = time.monotonic()
                        if now >= next_kill:
                            kills.append(_kill_one(http, now - t_start, len(kills)))
                            next_kill += kill_every_s
                        if now >= t_planned:
                            break
                        time.sleep(min(t_planned, next_kill) - now)
                    pool = good_b if rng.random() < good_share else bad_b
                    template, body, headers = pool[int(rng.integers(len(pool)))]
                    if not slots.acquire(blocking=False):
                        skipped += 1  # the client's own bound: never more than max_inflight open
                        continue
                    ex.submit(send, http, template, body, headers, t_planned - t_start)
            soak_s = time.monotonic() - t_start
            _wait_ready(http, workers, 300)
            restarts = _metric(http.get("/metrics").text, "a2pm_worker_restarts_total") - restarts0
            rss_end = process_tree_rss(server.proc.pid)
            server_pid = server.proc.pid
    scratch.cleanup()
    return _soak_report(records, kills, restarts, rss_start, rss_end, server_pid,
                        {"minutes": minutes, "rate_per_s": rate, "workers": workers,
                         "kill_every_s": kill_every_s, "good_share": good_share,
                         "seconds": soak_s, "not_sent_client_bound": skipped,
                         "kinds_good": len(good), "kinds_bad": len(bad)})


def _kill_one(http, at: float, turn: int) -> dict:
    """SIGKILL the worker of slot ``turn`` (mod the slots), or the next ready one after it."""
    info = http.get("/v1/info").json()["workers"]
    order = info[turn % len(info):] + info[:turn % len(info)]
    live = [w for w in order if w["pid"] and w["ready"]]
    if not live:
        return {"at": at, "pid": None, "busy": None}
    victim = live[0]
    try:
        os.kill(victim["pid"], signal.SIGKILL)
    except ProcessLookupError:
        return {"at": at, "pid": victim["pid"], "busy": victim["busy"], "gone": True}
    return {"at": at, "pid": victim["pid"], "busy": victim["busy"], "slot": victim["index"]}


def _wait_ready(http, workers: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        r = http.get("/readyz")
        if r.status_code == 200 and r.json().get("workers_ready") == workers:
            return
        time.sleep(0.5)


def _soak_report(records, kills, restarts, rss_start, rss_end, server_pid, params) -> dict:
    statuses = Counter(r["status"] for r in records)
    by_kind: dict[str, Counter] = {}
    for r in records:
        by_kind.setdefault(r["kind"], Counter())[r["status"]] += 1
    lat = [r["seconds"] for r in records]
    lat_ok = [r["seconds"] for r in records if r["status"] == 200 and r["kind"].startswith("good")]
    n_502 = statuses.get(502, 0)
    n_kills = sum(1 for k in kills if k.get("pid") and not k.get("gone"))
    other_5xx = sum(n for s, n in statuses.items() if s >= 500 and s != 502)
    total = {"start": sum(p["rss_bytes"] for p in rss_start.values()),
             "end": sum(p["rss_bytes"] for p in rss_end.values())}
    server = {"start": rss_start.get(server_pid, {}).get("rss_bytes"),
              "end": rss_end.get(server_pid, {}).get("rss_bytes")}
    growth = total["end"] / total["start"] - 1 if total["start"] else None
    server_growth = server["end"] / server["start"] - 1 if server["start"] and server["end"] else None
    return {**params, "n_requests": len(records),
            "statuses": {str(k): v for k, v in sorted(statuses.items())},
            "by_kind": {k: {str(s): n for s, n in sorted(c.items())} for k, c in sorted(by_kind.items())},
            "p50_seconds": _percentile(lat, 50), "p95_seconds": _percentile(lat, 95),
            "p50_good_seconds": _percentile(lat_ok, 50), "p95_good_seconds": _percentile(lat_ok, 95),
            "kills": kills, "n_kills": n_kills, "n_502": n_502, "n_other_5xx": other_5xx,
            "n_no_answer": statuses.get(0, 0),
            "unexpected": [r for r in records if not r["expected"] and r["status"] != 502][:20],
            "worker_restarts": restarts,
            "rss_start": {str(k): v for k, v in rss_start.items()},
            "rss_end": {str(k): v for k, v in rss_end.items()},
            "rss_total_start_bytes": total["start"], "rss_total_end_bytes": total["end"],
            "rss_total_growth": growth,
            "rss_server_start_bytes": server["start"], "rss_server_end_bytes": server["end"],
            "rss_server_growth": server_growth,
            "ok": (other_5xx == 0 and n_502 <= n_kills and statuses.get(0, 0) == 0
                   and params["not_sent_client_bound"] == 0
                   and all(r["expected"] or r["status"] == 502 for r in records)
                   and growth is not None and growth < 0.10)}
