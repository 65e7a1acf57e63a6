"""A worker's memory over a 100-pair run through `a2pm serve` with its defaults (issue 36,
docs/performance.md "Per-image work once"): 100 pairs of the dev sets (strecha 57, indoor 40,
temple 3), each with its K, one request at a time, on a fresh cache; then each worker's peak
and current resident memory from /proc (VmHWM, VmRSS), as one JSON line.

    .venv/bin/python scripts/worker_memory.py     # from the repository root, ../shared beside
"""
import json
import os
import tempfile
import time
from pathlib import Path
import httpx
from service.launch import ServerProcess

data = Path(os.environ.get("A2PM_TEST_DATA", "../shared/data"))
rows = []
for name, n in (("strecha", 57), ("indoor", 40), ("temple", 3)):
    for line in (data / name / "pairs.jsonl").read_text().splitlines()[:n]:
        r = json.loads(line); r["root"] = data / name; rows.append(r)

def mem(pid):
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmHWM", "VmRSS")):
            k, v = line.split(":"); out[k] = int(v.split()[0]) / 2 ** 20  # GiB
    return out

with tempfile.TemporaryDirectory() as cache, ServerProcess(workers=2, env={"A2PM_CACHE_DIR": cache}) as server:
    http = httpx.Client(base_url=server.url, timeout=900)
    t0 = time.perf_counter(); codes = []; used = {}
    for i, r in enumerate(rows):
        files = {"image0": ("a", (r["root"] / r["image0"]).read_bytes()),
                 "image1": ("b", (r["root"] / r["image1"]).read_bytes())}
        resp = http.post("/v1/match", files=files, data={"options": json.dumps({"K0": r["K0"], "K1": r["K1"]})})
        codes.append(resp.status_code)
        if resp.status_code == 200:
            used[resp.json()["area_used"]] = used.get(resp.json()["area_used"], 0) + 1
    seconds = time.perf_counter() - t0
    workers = http.get("/v1/info").json()["workers"]
    print(json.dumps({"pairs": len(rows), "ok": codes.count(200), "seconds": round(seconds, 1),
                      "area_used": used,
                      "workers": [{"pid": w["pid"], **{k: round(v, 2) for k, v in mem(w["pid"]).items()}} for w in workers]}))
