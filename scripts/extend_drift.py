"""Does a map drift when it is extended again and again?  (issue 38's third target)

A map is built (``a2pm map build``, exhaustive, the known K) from the first ``--base``
sorted images of a set, then extended with each of the others, one image per extension
(each extension reads the version before and writes the next, as the service does).  A map
is then built from scratch from the same images.  Printed per step: images, 3D points, the
model's mean reprojection error and the extension's seconds; then both maps' figures, the
ratio of their reprojection errors (target <= 1.1) and, against the set's truth, the
median position and rotation error of every registered camera after a similarity fit.

    .venv/bin/python scripts/extend_drift.py --set ../shared/data/sfm/temple-ring --base 6

``--set`` given more than once: one map of several scenes (a reconstruction each), the
images named ``SET_NAME``; the first map holds the first ``--base`` images of each set and
the extensions take the others in turn, a set after another (``--extensions N``: the first
N), so that ten extensions can be run where no dev set has ten images beyond a base.

    .venv/bin/python scripts/extend_drift.py --set ../shared/data/sfm/fountain-P11 \
        --set ../shared/data/sfm/entry-P10 --base 3 --extensions 10
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _cameras_error(path: Path, truth: dict) -> dict:
    """Median position (the truth's units, and % of the cameras' extent) and rotation
    error (deg) of the registered cameras after a similarity fit of their centres, a fit
    per reconstruction (of 3 cameras or more), the errors pooled."""
    from a2pm.geometry import rotation_error_deg
    from a2pm.localize import Map
    from a2pm.sfm.reconstruction import umeyama
    pos, rel, rot = [], [], []
    for rec in Map.load(path).models:
        ims = [rec.images[i] for i in rec.reg_image_ids() if rec.images[i].name in truth]
        if len(ims) < 3:
            continue
        src = np.array([im.projection_center() for im in ims])
        dst = np.array([truth[im.name].center for im in ims])
        s, R, t = umeyama(src, dst)
        extent = max(np.linalg.norm(a - b) for a in dst for b in dst)
        err = [np.linalg.norm(s * R @ c + t - d) for c, d in zip(src, dst)]
        pos += err
        rel += [e / extent for e in err]
        rot += [rotation_error_deg(im.cam_from_world().rotation.matrix() @ R.T,
                                   truth[im.name].R) for im in ims]
    return {"cameras": len(pos), "position_median": float(np.median(pos)),
            "position_median_of_extent": float(np.median(rel)),
            "rotation_median_deg": float(np.median(rot))}


def _scenes(sets: list[Path], base: int, work: Path) -> tuple[Path, Path, list, list]:
    """``(images, cameras, base names, the others in extension order)``: one set as it
    is; several merged under ``work/scenes`` (``SET_NAME``, the cameras file renamed)."""
    from a2pm.sfm import pairs as pairs_step
    if len(sets) == 1:
        names = pairs_step.list_images(sets[0] / "images")
        return sets[0] / "images", sets[0] / "cameras.jsonl", names[:base], names[base:]
    images, lines, first, rests = work / "scenes" / "images", [], [], []
    images.mkdir(parents=True, exist_ok=True)
    for root in sets:
        names = pairs_step.list_images(root / "images")
        for n in names:
            target = images / f"{root.name}_{n}"
            if not target.exists():
                os.symlink((root / "images" / n).resolve(), target)
        for line in (root / "cameras.jsonl").read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                folder, _, name = row["image"].rpartition("/")
                row["image"] = f"{folder}/{root.name}_{name}" if folder else \
                    f"{root.name}_{name}"
                lines.append(json.dumps(row))
        first += [f"{root.name}_{n}" for n in names[:base]]
        rests.append([f"{root.name}_{n}" for n in names[base:]])
    cameras = work / "scenes" / "cameras.jsonl"
    cameras.write_text("\n".join(lines) + "\n")
    turns = [rest[i] for i in range(max(map(len, rests))) for rest in rests if i < len(rest)]
    return images, cameras, first, turns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", required=True, action="append",
                    help="a folder with images/ and cameras.jsonl (more than once: one map "
                         "of several scenes)")
    ap.add_argument("--base", type=int, default=6, help="images of the first map (of each set)")
    ap.add_argument("--extensions", type=int, help="at most this many extensions")
    ap.add_argument("--work", help="keep the maps here (default: a temporary folder)")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--max-reprojection", type=float,
                    help="a2pm.localize.extend's max_reprojection_px (default its own)")
    args = ap.parse_args()
    from a2pm.bench.extend import _folder, _map_figures, _pipeline
    from a2pm.localize import build
    from a2pm.localize.extend import extend, read_new_images
    from a2pm.sfm._io import read_camera_lines
    work = Path(args.work or tempfile.mkdtemp(prefix="a2pm-drift."))
    source, cameras, base, rest = _scenes([Path(s) for s in args.set], args.base, work)
    rest = rest[:args.extensions] if args.extensions is not None else rest
    names = base + rest
    # the file's paths come back resolved (a merged set's links to the sets' own files)
    cams = {p.resolve(): c for p, c in read_camera_lines(cameras).items()}
    truth = {n: cams[(source / n).resolve()] for n in names if (source / n).resolve() in cams}
    kw = dict(cameras=[cameras], exhaustive=True, overwrite=True, progress=False)
    current = work / "map-0"
    build(_folder(work / "base", base, source), current,
          pipeline=_pipeline(work / "cache-base", "auto"), **kw)
    steps = [{"step": 0, "added": None, **_map_figures(current), "seconds": None}]
    print(json.dumps(steps[-1]), flush=True)
    pipeline = _pipeline(work / "cache-extend", "auto")
    for i, name in enumerate(rest, 1):
        one = _folder(work / f"new-{i}", [name], source)
        nxt = work / f"map-{i}"
        t0 = time.perf_counter()
        conf = {} if args.max_reprojection is None else \
            {"max_reprojection_px": args.max_reprojection}
        r = extend(current, read_new_images(one, [cameras]), nxt, conf=conf, pipeline=pipeline)
        seconds = time.perf_counter() - t0
        if r["written"]:
            current = nxt
        steps.append({"step": i, "added": name if r["written"] else None,
                      "refused": [x["message"] for x in r["refused"]],
                      **_map_figures(current), "seconds": round(seconds, 2)})
        print(json.dumps(steps[-1]), flush=True)
    kept = [n for n in names if n in set(_registered(current))]
    scratch = work / "map-scratch"
    t0 = time.perf_counter()
    build(_folder(work / "all", kept, source), scratch,
          pipeline=_pipeline(work / "cache-scratch", "auto"), **kw)
    out = {"set": "+".join(Path(s).name for s in args.set), "base": base, "steps": steps,
           "extended": {**_map_figures(current), **_cameras_error(current, truth)},
           "scratch": {**_map_figures(scratch), **_cameras_error(scratch, truth),
                       "seconds": round(time.perf_counter() - t0, 2)}}
    e, s = out["extended"]["reprojection_error_px"], out["scratch"]["reprojection_error_px"]
    out["reprojection_ratio"] = round(e / s, 3) if e and s else None
    print(json.dumps({k: v for k, v in out.items() if k != "steps"}, indent=1))
    if args.json:
        from a2pm.atomic import write_json_atomic
        write_json_atomic(args.json, out)


def _registered(path: Path) -> list[str]:
    from a2pm.localize import info
    return [n for m in info(path)["models"] for n in m["images"]]


if __name__ == "__main__":
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    main()
