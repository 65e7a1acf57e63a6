"""``a2pm bench localize --extend SET``: a map grown with new images against one rebuilt.

Protocol (docs/localization.md, "Maps that grow"): the sorted images of a set (a folder
with ``images/`` and ``cameras.jsonl``) are dealt into three parts, image i to part
``i % 3``, so every part spans the whole scene:

1. map A is built (``a2pm map build``, exhaustive pairs, the known K) from part 1;
2. map A is extended with part 2 (:func:`a2pm.localize.extend.extend`) -> map A+B;
3. map AB is built from scratch from parts 1 and 2, as an owner does today;
4. part 3's images are localized in both (:func:`.localize.bench_localize`, the truth of
   ``cameras.jsonl``).

Each step runs on a fresh, empty cache of its own (the extension reads map A's stored
features, as a service does; nothing else is shared), so the seconds of the extension and
of the rebuild each include every extraction and match they need.  Reported per set: images
registered, model reprojection error, 3D points, the queries' localization counts and
median / max position and rotation errors on each map, their ratios (extended / rebuilt),
and the extension's seconds against the rebuild's.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError

__all__ = ["bench_extend", "split_thirds"]


def split_thirds(names: Sequence[str]) -> tuple[list[str], list[str], list[str]]:
    """Image i of the sorted names to part ``i % 3``."""
    names = sorted(names)
    return names[0::3], names[1::3], names[2::3]


def _folder(root: Path, names: Sequence[str], source: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for n in names:
        target = root / n
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            os.symlink((source / n).resolve(), target)
    return root


def _pipeline(cache_dir: Path, device: str):
    from ..cache import Cache
    from ..pipeline import Pipeline
    return Pipeline(device=device, cache=Cache(cache_dir))


def _map_figures(path: Path) -> dict:
    from ..localize.maps import info
    i = info(path)
    models = i["models"]
    obs = [m["n_points3d"] * (m["mean_track_length"] or 0) for m in models]
    err = [m["mean_reprojection_error_px"] or 0 for m in models]
    return {"registered": i["n_images"], "models": len(models),
            "points3d": int(sum(m["n_points3d"] for m in models)),
            "reprojection_error_px": round(float(np.dot(obs, err) / sum(obs)), 4)
            if sum(obs) else None}


def _queries(bench: dict, rows_path: Path) -> dict:
    rows = [json.loads(line) for line in rows_path.read_text().splitlines() if line]
    pos = [r["position_error"] for r in rows if r["position_error"] is not None]
    rot = [r["rotation_error_deg"] for r in rows if r["rotation_error_deg"] is not None]
    rel = [r["relative_rotation_error_deg"] for r in rows
           if r.get("relative_rotation_error_deg") is not None]
    return {"n_queries": bench["n_queries"], "n_localized": bench["n_localized"],
            "position_error_median": bench["position_error_median"],
            "position_error_max": max(pos) if pos else None,
            "rotation_error_median_deg": bench["rotation_error_median_deg"],
            "rotation_error_max_deg": max(rot) if rot else None,
            # free of the alignment (a2pm.bench.localize._judge): against the database image
            # with the most inliers
            "relative_rotation_error_median_deg": float(np.median(rel)) if rel else None,
            "per_query": {r["name"]: [r["position_error"], r["rotation_error_deg"]]
                          for r in rows}}


def _ratio(a, b):
    return round(a / b, 3) if a is not None and b else None


def bench_one(set_dir: Path, work: Path, device: str = "auto", conf: Mapping | None = None,
              progress: bool = False) -> dict:
    from ..localize import maps
    from ..localize.extend import extend, read_new_images
    from ..sfm import pairs as pairs_step
    from .localize import bench_localize
    cameras = set_dir / "cameras.jsonl"
    images = set_dir / "images"
    if not cameras.is_file() or not images.is_dir():
        raise InputError(f"--extend: {set_dir} needs images/ and cameras.jsonl", field="extend")
    a, b, c = split_thirds(pairs_step.list_images(images))
    if min(len(a), len(b), len(c)) < 2:
        raise InputError(f"--extend: {set_dir} has too few images for three parts of 2",
                         field="extend")
    dirs = {k: _folder(work / f"part-{k}", names, images)
            for k, names in (("a", a), ("b", b), ("c", c), ("ab", a + b))}
    build = dict(cameras=[cameras], pipeline=None, overwrite=True, progress=progress,
                 exhaustive=True)
    maps.build(dirs["a"], work / "map-a", **{**build, "pipeline": _pipeline(work / "cache-a",
                                                                            device)})
    t0 = time.perf_counter()
    grown = extend(work / "map-a", read_new_images(dirs["b"], [cameras]), work / "map-a+b",
                   conf=conf, pipeline=_pipeline(work / "cache-extend", device),
                   progress=progress)
    extend_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    maps.build(dirs["ab"], work / "map-ab", **{**build, "pipeline": _pipeline(work / "cache-ab",
                                                                              device)})
    rebuild_s = time.perf_counter() - t0
    out = {"set": set_dir.name, "parts": {"a": a, "b": b, "c": c},
           "extension": {"added": [r["name"] for r in grown["added"]],
                         "refused": grown["refused"], "points_added": grown["points_added"],
                         "reprojection_error_px": grown["reprojection_error_px"]}}
    for key, path in (("extended", work / "map-a+b"), ("rebuilt", work / "map-ab")):
        if not path.is_dir():
            out[key] = None
            continue
        details = work / f"queries-{key}.jsonl"
        q = bench_localize(path, dirs["c"], [cameras],
                           pipeline=_pipeline(work / f"cache-q-{key}", device),
                           details=str(details), progress=progress)
        out[key] = {**_map_figures(path), **_queries(q, details)}
    e, r = out["extended"], out["rebuilt"]
    if e and r:
        out["ratios"] = {k: _ratio(e[k], r[k]) for k in (
            "position_error_median", "position_error_max", "rotation_error_median_deg",
            "rotation_error_max_deg", "relative_rotation_error_median_deg",
            "reprojection_error_px")}
    out["seconds"] = {"extension": round(extend_s, 2), "rebuild": round(rebuild_s, 2),
                      "ratio": _ratio(extend_s, rebuild_s)}
    return out


def bench_extend(sets: Sequence[str | os.PathLike], work: str | os.PathLike | None = None,
                 device: str = "auto", conf: Mapping | None = None,
                 progress: bool = True) -> dict:
    """:func:`bench_one` per set folder; ``work`` keeps the maps (else a temporary folder,
    removed).  Returns ``{"sets": [...], "mean": {...}}``."""
    scratch = None
    if work is None:
        scratch = work = tempfile.mkdtemp(prefix="a2pm-bench-extend.")
    work = Path(work)
    try:
        rows = [bench_one(Path(s), work / Path(s).name, device, conf, progress) for s in sets]
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    mean = {}
    for key in ("position_error_median", "rotation_error_median_deg",
                "relative_rotation_error_median_deg", "reprojection_error_px"):
        vals = [r["ratios"][key] for r in rows if r.get("ratios") and r["ratios"][key]]
        mean[f"{key}_ratio"] = round(float(np.mean(vals)), 3) if vals else None
    vals = [r["seconds"]["ratio"] for r in rows if r["seconds"]["ratio"]]
    mean["seconds_ratio"] = round(float(np.mean(vals)), 3) if vals else None
    return {"sets": rows, "mean": mean}
