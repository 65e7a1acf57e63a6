"""Do queries wait for a map extension?  (issue 38's second target)

A real ``a2pm serve`` with 2 workers (one core each on this 2-core machine) serves a map
(``--map``, e.g. the first third of fountain-P11 as ``a2pm bench localize --extend`` builds
it); the ``--queries`` are localized one after another on the idle map, then again while
``POST /v1/maps/{id}/images`` adds the ``--new`` images on the other worker.  Printed: each
query's latency, failures, the medians and their ratio (target <= 1.2, none failed), and the
extension's seconds.  Both rounds run in this process against the same server, one after
the other (a warm-up round first, so both find the map loaded on both workers).  Every query
sent is a never-seen image (the file without its last ``n`` columns, ``n`` the query's number:
its principal point stays), so no answer comes from the cache: each query extracts its
features and matches its database images.

    .venv/bin/python scripts/extend_queries.py --map /tmp/w/fountain-P11/map-a \
        --new /tmp/w/fountain-P11/part-b --queries /tmp/w/fountain-P11/part-c \
        --cameras ../shared/data/sfm/fountain-P11/cameras.jsonl
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path


def _novel(path: Path, n: int) -> bytes:
    """The image without its last ``n`` columns (a new content key, the same K), as JPEG."""
    import cv2
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)[:, :-n]
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", required=True, help="a map folder")
    ap.add_argument("--new", required=True, help="a folder of images to add")
    ap.add_argument("--queries", required=True, help="a folder of query images")
    ap.add_argument("--cameras", required=True, help="cameras.jsonl with every image's K")
    ap.add_argument("--rounds", type=int, default=3, help="passes over the queries per phase")
    args = ap.parse_args()
    import httpx

    from a2pm.localize import pack
    from a2pm.sfm import pairs as pairs_step
    from a2pm.sfm._io import read_camera_lines
    from service.launch import ServerProcess
    K = {p.name: c.K.tolist() for p, c in read_camera_lines(args.cameras).items()}
    queries = [Path(args.queries) / n for n in pairs_step.list_images(Path(args.queries))]
    new = [Path(args.new) / n for n in pairs_step.list_images(Path(args.new))]
    work = Path(tempfile.mkdtemp(prefix="a2pm-extend-queries."))
    archive = pack(args.map, work / "map.tar.gz")
    env = {"A2PM_MAPS_DIR": str(work / "maps"), "A2PM_CACHE_DIR": str(work / "cache"),
           "A2PM_DEADLINE_S": "600"}
    with ServerProcess(workers=2, env=env) as server, \
            httpx.Client(base_url=server.url, timeout=600) as http:
        with open(archive, "rb") as f:
            r = http.post("/v1/maps", files={"archive": ("map.tar.gz", f)}, data={"id": "m"})
        r.raise_for_status()

        sent = [0]

        def query(path: Path) -> tuple[float, int, bool]:
            sent[0] += 1
            blob = _novel(path, sent[0])
            t0 = time.perf_counter()
            r = http.post("/v1/localize", data={"map": "m", "options": json.dumps(
                {"K": K[path.name]})}, files={"image": (path.name, blob)})
            ok = r.status_code == 200 and r.json()["localized"]
            return time.perf_counter() - t0, r.status_code, ok

        # warm-up: both workers load the map (two queries at once)
        threads = [threading.Thread(target=query, args=(queries[i % len(queries)],))
                   for i in range(2)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        idle = [query(q) for _ in range(args.rounds) for q in queries]
        result: dict = {}

        def grow():
            t0 = time.perf_counter()
            files = [("images", (p.name, p.read_bytes())) for p in new]
            r = http.post("/v1/maps/m/images", files=files, data={"options": json.dumps(
                {"K": {p.name: K[p.name] for p in new}})})
            result.update(status=r.status_code, seconds=time.perf_counter() - t0,
                          body=r.json())
        grower = threading.Thread(target=grow)
        grower.start()
        time.sleep(0.5)  # the extension is on its worker
        busy = []
        while grower.is_alive():
            for q in queries:
                busy.append(query(q))
                if not grower.is_alive():
                    break
        grower.join()
    med_idle = statistics.median(x[0] for x in idle)
    med_busy = statistics.median(x[0] for x in busy) if busy else None
    out = {"idle": {"n": len(idle), "median_s": round(med_idle, 3),
                    "failed": sum(1 for x in idle if not x[2])},
           "during_extension": {"n": len(busy), "median_s": round(med_busy, 3) if busy else None,
                                "max_s": round(max(x[0] for x in busy), 3) if busy else None,
                                "failed": sum(1 for x in busy if not x[2]),
                                "statuses": sorted({x[1] for x in busy})},
           "ratio": round(med_busy / med_idle, 3) if busy else None,
           "extension": {"status": result.get("status"),
                         "seconds": round(result.get("seconds", 0.0), 2),
                         "added": [a["name"] for a in result.get("body", {}).get("added", [])],
                         "version": result.get("body", {}).get("version")}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
