"""The cost of a2pm's SfM as the work grows: docs/sfm.md's table of issue 37.

The four dev SfM sets mixed into one folder (names prefixed by their scene: 45 images), and
its first 10, 20 and 40 images taken round-robin over the scenes (every subset holds every
scene).  Each size is matched three ways: every pair, and each image with its 5 and its 10
nearest by the retrieval descriptor (``a2pm.sfm.match_pairs``, the defaults otherwise, a
fresh cache per run, so each run extracts its images), then mapped with COLMAP's incremental
mapper keeping every model.  Printed per run: pairs, seconds (matching, mapping, total),
registered images, models, and whether every model holds one scene only (retrieval must not
join the scenes) with each scene's registered share.

    .venv/bin/python scripts/sfm_cost.py [--sizes 10 20 40 45] [--work DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "sfm"
SCENES = ("fountain-P11", "Herz-Jesus-P8", "entry-P10", "temple-ring")


def mixed_folder(root: Path, size: int) -> Path:
    """``root/mixed-SIZE/images`` (symlinks ``<scene>-<name>``) and its ``cameras.jsonl``."""
    per_scene = {s: [json.loads(x) for x in (DATA / s / "cameras.jsonl").read_text().splitlines()
                     if x.strip()] for s in SCENES}
    order = []  # round-robin over the scenes
    for i in range(max(len(v) for v in per_scene.values())):
        order += [(s, rows[i]) for s, rows in per_scene.items() if i < len(rows)]
    folder = root / f"mixed-{size}"
    (folder / "images").mkdir(parents=True, exist_ok=True)
    lines = []
    for scene, row in order[:size]:
        name = f"{scene}-{Path(row['image']).name}"
        link = folder / "images" / name
        if not link.exists():
            os.symlink(DATA / scene / row["image"], link)
        lines.append(json.dumps({**row, "image": f"images/{name}"}))
    (folder / "cameras.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def run(folder: Path, out: Path, pairs: dict) -> dict:
    from a2pm.cache import Cache
    from a2pm.pipeline import Pipeline
    from a2pm.sfm import reconstruction
    from a2pm.sfm.run import match_pairs

    cache = Cache(out.parent / f"{out.name}-cache")
    t0 = time.perf_counter()
    done = match_pairs(None, folder / "images", out, cameras=folder / "cameras.jsonl",
                       progress=False, pipeline=Pipeline(cache=cache), **pairs)
    t1 = time.perf_counter()
    models = reconstruction.map_database(None, out, folder / "images", known_intrinsics=True)
    t2 = time.perf_counter()
    cache.close()
    names = sorted({n for line in (out / "pairs.txt").read_text().splitlines()
                    for n in line.split()})
    scenes = {s: sum(n.startswith(s + "-") for n in names) for s in SCENES}
    registered = {s: 0 for s in SCENES}
    pure = True
    for rec in models:
        in_model = {next(s for s in SCENES if im.name.startswith(s + "-"))
                    for im in rec.images.values() if im.has_pose}
        pure &= len(in_model) == 1
        for im in rec.images.values():
            if im.has_pose:
                registered[next(s for s in SCENES if im.name.startswith(s + "-"))] += 1
    return {"images": len(names), "pairs": done["n_pairs"],
            "verified_pairs": done["verified_pairs"], "match_s": t1 - t0,
            "mapping_s": t2 - t1, "seconds": t2 - t0,
            "registered": sum(registered.values()), "models": len(models),
            "models_one_scene_each": pure,
            "registered_per_scene": {s: f"{registered[s]}/{scenes[s]}" for s in SCENES},
            "timings": done["timings"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40, 45])
    ap.add_argument("--modes", nargs="+", default=["exhaustive", "retrieval:5", "retrieval:10"])
    ap.add_argument("--work", help="keep the run folders here (default: a temporary folder)")
    ap.add_argument("--json", help="write the rows here too")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="a2pm-sfm-cost-") as scratch:
        root = Path(args.work or scratch)
        for size in args.sizes:
            folder = mixed_folder(root, size)
            for mode in args.modes:
                pairs = ({"exhaustive": True} if mode == "exhaustive"
                         else {"retrieval": int(mode.split(":")[1])})
                row = {"size": size, "mode": mode,
                       **run(folder, root / f"out-{size}-{mode.replace(':', '')}", pairs)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| images | pairs | pair count | match s | mapping s | total s | registered | "
          "models | one scene a model | registered per scene (" + ", ".join(SCENES) + ") |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['mode']} | {r['pairs']} | {r['match_s']:.0f} | "
              f"{r['mapping_s']:.1f} | {r['seconds']:.0f} | {r['registered']} / {r['images']} | "
              f"{r['models']} | {'yes' if r['models_one_scene_each'] else 'no'} | "
              f"{', '.join(r['registered_per_scene'].values())} |")
    if args.json:
        sys.path.insert(0, str(REPO))
        from a2pm.atomic import write_json_atomic
        write_json_atomic(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
