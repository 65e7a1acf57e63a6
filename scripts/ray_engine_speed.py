"""The Ray engine against the embedded path: docs/sfm.md's figures of issue 37.

``a2pm.sfm.match_pairs`` on one set, the same pairs, ``a2pm sfm``'s defaults otherwise, each
run on a fresh cache (every image extracted in the run): the embedded path (this process),
then ``--engine ray`` with 1 and with 2 workers on a local cluster that the run starts and
stops (its start is in the time, as a user pays it; ``--address`` joins a running one
instead).  Prints each run's seconds (per-image step, pairs, total) and the ratios: Ray at 1
worker over embedded, and the throughput of 2 workers over 1.

    .venv/bin/python scripts/ray_engine_speed.py [--images DIR] [--sequential N|0] [--address ADDR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOUNTAIN = REPO.parent / "shared" / "data" / "sfm" / "fountain-P11"


def run(images: Path, out: Path, sequential: int | None, **engine) -> dict:
    from a2pm.cache import Cache
    from a2pm.pipeline import Pipeline
    from a2pm.sfm.run import match_pairs

    cache_dir = out.parent / f"{out.name}-cache"
    kw = dict(engine)
    if kw.get("engine", "local") == "local":
        kw["pipeline"] = Pipeline(cache=Cache(cache_dir))
    else:  # the actors' disk tier (one machine): the same fresh folder
        import os
        os.environ["A2PM_CACHE_DIR"] = str(cache_dir)
    t0 = time.perf_counter()
    pairs = {"sequential": sequential} if sequential else {"exhaustive": True}
    done = match_pairs(None, images, out, cameras=images.parent / "cameras.jsonl",
                       progress=False, **pairs, **kw)
    return {"seconds": time.perf_counter() - t0, "pairs": done["n_pairs"],
            "timings": done["timings"], "workers": done["workers"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path, default=FOUNTAIN / "images")
    ap.add_argument("--sequential", type=int, default=3, help="0: every pair")
    ap.add_argument("--address", default=None)
    args = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory(prefix="a2pm-ray-speed-") as scratch:
        root = Path(scratch)
        rows["embedded"] = run(args.images, root / "embedded", args.sequential)
        for n in (1, 2):
            rows[f"ray x{n}"] = run(args.images, root / f"ray{n}", args.sequential,
                                    engine="ray", workers=n, address=args.address)
    for label, r in rows.items():
        t = r["timings"]
        print(f"{label:9s} {r['pairs']} pairs  {r['seconds']:6.1f} s  (images "
              f"{t.get('images', 0):.1f} s, pairs {t['pairs']:.1f} s)  "
              f"extractions {sum(w['extractions'] for w in r['workers'])}")
    one, two = rows["ray x1"]["seconds"], rows["ray x2"]["seconds"]
    print(f"ray x1 / embedded: {one / rows['embedded']['seconds']:.2f}x the seconds")
    print(f"ray x2 over ray x1: {one / two:.2f}x the throughput")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
