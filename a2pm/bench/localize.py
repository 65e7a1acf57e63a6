"""``a2pm bench localize``: localization against ground-truth cameras; ``a2pm bench
retrieval``: retrieval time against synthetic index sizes.

Protocol (docs/localization.md): a map of some images of a set (the even ones), queries
the others (the odd ones), ``cameras.jsonl`` giving every image's K and true pose.  Each
reconstruction of the map is aligned to the truth by a similarity fit of its database
cameras' centres (Umeyama, :func:`a2pm.sfm.reconstruction.umeyama`); a localized query's
pose is brought into the truth's frame by that similarity and compared with its true
pose: position error (the truth's units) and rotation error (degrees).

- A query counts as localized only in its own scene: the reconstruction it was localized
  in must hold database images of the query's ``cameras.jsonl`` (one file per scene),
  aligned to that file's truth.
- ``retrieval_recall_at_k``: per query, the share of its truly covisible database images
  among the ``k`` retrieved (of ``min(k, covisible)``), averaged over the queries.  A
  database image is truly covisible with a query when at least :data:`COVISIBLE_POINTS` of
  its 3D points (aligned to the truth) project into the query's true view, in front of
  it, seen from directions within :data:`COVISIBLE_ANGLE_DEG` of the query's.
- ``stages_per_query``: the mean seconds of each stage of a query (decode, features,
  retrieval, matching, correspondences, pose, total: :data:`a2pm.localize.localize.TIMING_KEYS`);
- ``seconds_per_query``: the mean wall time of a localization on a warm map (the
  warm-up is not counted; the query's own features are computed inside it).
- With ``match_calls``: per query, right after it, the same localization again with the
  query's features cached too (``seconds_per_query_warm``), and one
  :meth:`a2pm.pipeline.Pipeline.match` call per database image it matched, with the same
  matcher, area, size and matcher settings, each decoding both images from their files,
  as ``POST /v1/match``'s worker runs it (``match_calls_seconds``: their sum, the mean over
  the queries); ``ratio_to_matches`` = ``seconds_per_query_warm / match_calls_seconds``.
  Both sides go through the same ``Pipeline.match`` with the same cache, in the same
  process, interleaved query by query (so the machine's load falls on both alike); the
  HTTP transfer of a real ``/v1/match`` call is not in it.
- With ``arbitrary_scale`` the position errors are shares of the largest distance between
  two database cameras of the query's scene, and the keys say so
  (``position_error_median_of_extent``; recall at "0.5%,1deg", "1%,1deg", "5%,5deg").
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError
from ..localize.localize import TIMING_KEYS

__all__ = ["bench_localize", "bench_retrieval", "METRIC_RECALL",
           "RELATIVE_RECALL", "COVISIBLE_POINTS", "COVISIBLE_ANGLE_DEG"]

#: (key, position threshold in the truth's units, rotation threshold in degrees)
METRIC_RECALL = (("0.05m,1deg", 0.05, 1.0), ("0.25m,2deg", 0.25, 2.0), ("0.5m,5deg", 0.5, 5.0))
#: (key, position threshold as a share of the extent, rotation threshold in degrees)
RELATIVE_RECALL = (("0.5%,1deg", 0.005, 1.0), ("1%,1deg", 0.01, 1.0), ("5%,5deg", 0.05, 5.0))
COVISIBLE_POINTS = 20   # choice: a pair COLMAP's mapper would use (min_num_matches 15) and more
COVISIBLE_ANGLE_DEG = 60.0  # choice: beyond it a point's side is rarely the same surface


def _truth(cameras: Sequence) -> tuple[dict, dict]:
    """(resolved path -> (Camera, scene), sha256 -> (Camera, scene)); scene = file index."""
    from ..localize.maps import sha256_file
    from ..sfm._io import read_camera_lines
    by_path, by_hash = {}, {}
    for scene, path in enumerate(cameras):
        for p, cam in read_camera_lines(path).items():
            if cam.R is None:
                raise InputError(f"--cameras: {path} gives no R, t for {p.name}: the bench "
                                 "needs ground-truth poses", field="cameras")
            by_path[p] = (cam, scene)
            if p.is_file():
                by_hash[sha256_file(p)] = (cam, scene)
    return by_path, by_hash


def _align(the_map, by_hash) -> dict[tuple[int, int], dict]:
    """Per (reconstruction, scene) with >= 3 database images of that scene registered in it:
    the similarity to that scene's truth and the scene's extent (the largest distance
    between two of those cameras).  Scenes that overlap (fountain-P11 and entry-P10 do) may
    share a reconstruction; each scene's truth has its own frame, hence one fit per scene."""
    from ..sfm.reconstruction import umeyama
    files = the_map.manifest["files"]
    out = {}
    for m, rec in enumerate(the_map.models):
        per_scene: dict[int, tuple[list, list]] = {}
        for im in rec.images.values():
            entry = files.get(f"images/{im.name}")
            hit = by_hash.get(entry["sha256"]) if entry and im.has_pose else None
            if hit is not None:
                est, gt = per_scene.setdefault(hit[1], ([], []))
                est.append(im.projection_center())
                gt.append(hit[0].center)
        for scene, (est, gt) in per_scene.items():
            if len(est) < 3:
                continue
            s, R, t = umeyama(np.array(est), np.array(gt))
            gt = np.array(gt)
            extent = float(max(np.linalg.norm(a - b) for a in gt for b in gt))
            out[(m, scene)] = {"s": s, "R": R, "t": t, "scene": scene, "extent": extent}
    return out


def _covisible(the_map, model: int, align: dict, cam) -> set[str]:
    """The database images of ``model`` truly covisible with a query whose true camera is
    ``cam`` (see the module's docstring)."""
    rec = the_map.models[model]
    ids, xyz = the_map.points3D(model)
    if not len(ids):
        return set()
    X = (align["s"] * (align["R"] @ xyz.T)).T + align["t"]
    Xc = (cam.R @ X.T).T + cam.t
    front = Xc[:, 2] > 0
    uv = (cam.K @ Xc.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) & \
        (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
    cq = cam.center
    cos_max = np.cos(np.radians(COVISIBLE_ANGLE_DEG))
    visible = {int(i): X[j] for j, i in enumerate(ids) if inside[j]}
    counts: Counter = Counter()
    centres = {}
    for im in rec.images.values():
        if im.has_pose:
            c = im.projection_center()
            centres[im.name] = align["s"] * align["R"] @ c + align["t"]
    for pid, Xw in visible.items():
        a = cq - Xw
        a /= np.linalg.norm(a) or 1.0
        for e in rec.points3D[pid].track.elements:
            name = rec.images[e.image_id].name
            b = centres[name] - Xw
            b /= np.linalg.norm(b) or 1.0
            if float(a @ b) >= cos_max:
                counts[name] += 1
    return {n for n, c in counts.items() if c >= COVISIBLE_POINTS}


def _setup(map_path, queries, cameras, conf, subset, pipeline):
    from ..localize.files import read_queries
    from ..localize.localize import Localizer
    from ..localize.maps import Map
    if not cameras:
        raise InputError("--cameras: the bench needs the ground-truth cameras", field="cameras")
    the_map = Map.load(map_path)
    loc = Localizer(the_map, conf, pipeline=pipeline)
    qs = read_queries(queries, subset)
    by_path, by_hash = _truth(cameras)
    for q in qs:
        if q.path.resolve() not in by_path:
            raise InputError(f"--cameras: no line for the query {q.name}", field="cameras")
    return the_map, loc, qs, by_path, by_hash, _align(the_map, by_hash)


def _judge(r: dict, cam, scene: int, aligned: dict, arbitrary_scale: bool,
           the_map=None, by_hash=None) -> dict:
    """A result against the truth: own_scene, position_error, rotation_error_deg and
    (with ``the_map``) relative_rotation_error_deg: the rotation from the database image
    with the most inliers to the query, against the truth's; free of the alignment, whose
    rotation a nearly collinear set of database centres leaves loose about their line."""
    from ..geometry import rotation_error_deg
    out = {"own_scene": None, "position_error": None, "rotation_error_deg": None,
           "relative_rotation_error_deg": None}
    if not r["localized"]:
        return out
    if the_map is not None and r["db_images"]:
        name = r["db_images"][0]["name"]
        entry = the_map.manifest["files"].get(f"images/{name}")
        hit = by_hash.get(entry["sha256"]) if entry else None
        rec = the_map.models[r["model"]]
        im = next((i for i in rec.images.values() if i.name == name and i.has_pose), None)
        if hit is not None and im is not None:
            R_db = im.cam_from_world().rotation.matrix()
            rel = np.array(r["cam_from_world"]["R"]) @ R_db.T
            out["relative_rotation_error_deg"] = float(rotation_error_deg(rel,
                                                                          cam.R @ hit[0].R.T))
    al = aligned.get((r["model"], scene))
    out["own_scene"] = al is not None  # the reconstruction holds database images of its scene
    if al is not None:
        R = np.array(r["cam_from_world"]["R"])
        t = np.array(r["cam_from_world"]["t"])
        c = al["s"] * al["R"] @ (-R.T @ t) + al["t"]
        err = float(np.linalg.norm(c - cam.center))
        out["position_error"] = err / al["extent"] if arbitrary_scale else err
        out["rotation_error_deg"] = float(rotation_error_deg(R @ al["R"].T, cam.R))
    return out


def _medians(rows) -> tuple:
    good = [x for x in rows if x["position_error"] is not None]
    if not good:
        return good, None, None
    return (good, float(np.median([x["position_error"] for x in good])),
            float(np.median([x["rotation_error_deg"] for x in good])))


def bench_localize(map_path, queries, cameras: Sequence | None, conf: Mapping | None = None,
                   subset: str = "all", arbitrary_scale: bool = False, pipeline=None,
                   details: str | None = None, sweep: Mapping | None = None,
                   progress: bool = True, match_calls: bool = False) -> dict:
    """Localize every query of ``queries`` (a folder or a list) in the map and judge it
    against ``cameras`` (one ``cameras.jsonl`` per scene, giving the database images' and
    the queries' true poses).  Returns exactly the keys of docs/localization.md.

    ``details``: also write every query's row (errors, retrieved and covisible images, the
    database images' inliers, timings) there, one JSON a line.  ``sweep``: ``{"json": OUT,
    "ks": [...], "radii": [...], "max_errors": [...]}``: with the same matches, the 2D-3D
    step and the pose redone for every (k' <= k: the k' best retrieved only, radius_px,
    max_error_px), and per setting n_localized and the median errors written to OUT (the
    figures behind those defaults).  ``match_calls``: also time the query warm against one
    match call per matched database image (the module's docstring)."""
    from tqdm.auto import tqdm
    the_map, loc, qs, by_path, by_hash, aligned = _setup(map_path, queries, cameras, conf,
                                                         subset, pipeline)
    loc.warm(progress=progress)
    rows, prepared = [], []
    for q in tqdm(qs, desc="a2pm bench localize", unit="query", disable=not progress):
        cam, scene = by_path[q.path.resolve()]
        t0 = time.perf_counter()
        p = loc._query(q.path, K=cam.K if q.K is None else q.K)  # = loc.localize, in two steps
        r = loc._answer(p)
        seconds = time.perf_counter() - t0
        prepared.append((p, cam, scene))
        versus = _versus_matches(loc, q.path, cam.K if q.K is None else q.K,
                                 p["names"]) if match_calls else {}
        covisible = set()
        for (m, sc), al in aligned.items():
            if sc == scene:
                covisible |= _covisible(the_map, m, al, cam)
        rows.append({"name": q.name, "scene": scene, "localized": r["localized"],
                     "reason": r["reason"], "model": r["model"], "inliers": r["inliers"],
                     "seconds": seconds,
                     **_judge(r, cam, scene, aligned, arbitrary_scale, the_map, by_hash),
                     "retrieved": [d["name"] for d in r["retrieved"] if d["score"] is not None],
                     "covisible": sorted(covisible), "db_images": r["db_images"],
                     "cam_from_world": r["cam_from_world"],
                     "timings": r["timings"], **versus})
    if details:
        from ..atomic import write_text_atomic
        write_text_atomic(details, "".join(json.dumps(x) + "\n" for x in rows))
    if sweep:
        _sweep(loc, prepared, aligned, arbitrary_scale, sweep)
    good, pos, rot = _medians(rows)
    k = loc.conf["k"]
    recalls = [len(set(x["retrieved"][:k]) & set(x["covisible"])) / min(k, len(x["covisible"]))
               for x in rows if x["covisible"]]
    thresholds = RELATIVE_RECALL if arbitrary_scale else METRIC_RECALL
    n = len(rows)
    extra = {}
    if match_calls and rows:
        warm = float(np.mean([x["seconds_warm"] for x in rows]))
        calls = float(np.mean([x["match_calls_seconds"] for x in rows]))
        extra = {"seconds_per_query_warm": warm, "match_calls_seconds": calls,
                 "match_calls": float(np.mean([x["match_calls"] for x in rows])),
                 "ratio_to_matches": warm / calls if calls else None}
    localized = sum(1 for x in rows if x["localized"])
    return {"n_queries": n, "n_localized": localized, "n_judged": len(good),
            "not_judged": _not_judged(rows, aligned, localized - len(good)),
            ("position_error_median_of_extent" if arbitrary_scale else
             "position_error_median"): pos,
            "rotation_error_median_deg": rot,
            "recall": {key: sum(1 for x in good if x["position_error"] <= p and
                                x["rotation_error_deg"] <= a) / n if n else None
                       for key, p, a in thresholds},
            "retrieval_recall_at_k": float(np.mean(recalls)) if recalls else None,
            "seconds_per_query": float(np.mean([x["seconds"] for x in rows])) if rows else None,
            "stages_per_query": {key: float(np.mean([x["timings"].get(key, 0.0) for x in rows]))
                                 for key in TIMING_KEYS} if rows else {},
            "k": k, "area": loc.conf["area"], "matcher": loc.conf["matcher"], **extra}


def _not_judged(rows, aligned: dict, count: int) -> str | None:
    """Why ``count`` localized queries have no position error (None when every one has)."""
    if not count:
        return None
    if not aligned:
        return (f"{count} localized quer{'y' if count == 1 else 'ies'} not judged: --cameras "
                "gives the truth of fewer than 3 of the map's database images of any scene, so "
                "the map's frame cannot be aligned to the truth's (give the database images' "
                "cameras too)")
    return (f"{count} localized quer{'y' if count == 1 else 'ies'} not judged: localized in a "
            "reconstruction that holds fewer than 3 database images of its scene with a true "
            "camera in --cameras")


def _versus_matches(loc, query, K, names) -> dict:
    """A query localized again (its features now cached) and, against it, one match call
    per database image in ``names`` as ``/v1/match``'s worker makes it (both images decoded
    from their files, then :meth:`Pipeline.match` with the localizer's options)."""
    from ..image_io import decode_image
    t0 = time.perf_counter()
    loc.localize(query, K=K)
    warm = time.perf_counter() - t0
    c = loc.conf
    query_bytes = Path(query).read_bytes()
    t0 = time.perf_counter()
    for name in names:
        image0 = decode_image(query_bytes, field="image0")
        image1 = decode_image(loc.map.image_path(name).read_bytes(), field="image1")
        loc.pipeline.match(image0, image1, area=c["area"], matcher=c["matcher"], size=c["size"],
                           matcher_conf=c["matcher_conf"] or None, max_matches=c["max_matches"])
    return {"seconds_warm": warm, "match_calls": len(names),
            "match_calls_seconds": time.perf_counter() - t0}


def _sweep(loc, prepared, aligned, arbitrary_scale: bool, sweep: Mapping) -> None:
    k = loc.conf["k"]
    out = {"n_queries": len(prepared), "k": k, "area": loc.conf["area"],
           "matcher": loc.conf["matcher"], "settings": []}
    ks = sorted({int(x) for x in sweep.get("ks", ())} | {k})
    settings = [(kk, radius, max_error) for kk in ks if kk <= k
                for radius in sweep.get("radii", (loc.conf["radius_px"],))
                for max_error in sweep.get("max_errors", (loc.conf["max_error_px"],))]
    for kk, radius, max_error in settings:
        rows, corr, inl = [], [], []
        for p, cam, scene in prepared:
            names = p["names"][:kk]
            sub = {**p, "names": names, "retrieved": p["retrieved"][:kk],
                   "matches": {n: p["matches"][n] for n in names}}
            r = loc._answer(sub, radius_px=radius, max_error_px=max_error)
            rows.append(_judge(r, cam, scene, aligned, arbitrary_scale))
            corr.append(r["n_correspondences"])
            inl.append(r["inliers"])
        good, pos, rot = _medians(rows)
        out["settings"].append({"k": kk, "radius_px": radius, "max_error_px": max_error,
                                "n_localized": len(good),
                                ("position_error_median_of_extent" if arbitrary_scale else
                                 "position_error_median"): pos,
                                "rotation_error_median_deg": rot,
                                "correspondences_median": float(np.median(corr)),
                                "inliers_median": float(np.median(inl))})
    from ..atomic import write_text_atomic
    write_text_atomic(Path(sweep["json"]), json.dumps(out, indent=1) + "\n")


def bench_retrieval(sizes: Sequence[int] = (1000, 10_000, 100_000), dim: int = 1024,
                    k: int = 5, queries: int = 50, seed: int = 0) -> dict:
    """Time :meth:`RetrievalIndex.search` (the scoring and the top-k, the query's VLAD
    aside) on synthetic indexes of unit vectors: per size, the median seconds a query,
    and the index's bytes on disk (float16) and in memory (float32)."""
    from ..localize.retrieval import RetrievalIndex
    rng = np.random.default_rng(seed)
    out = {"dim": dim, "k": k, "queries": queries, "sizes": {}}
    for n in sizes:
        desc = rng.standard_normal((n, dim), dtype=np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        index = RetrievalIndex([f"{i}" for i in range(n)], desc, np.zeros((1, dim), np.float32),
                               {}, {})
        q = rng.standard_normal((queries, dim), dtype=np.float32)
        times = []
        for row in q:
            t0 = time.perf_counter()
            index.search(row / np.linalg.norm(row), k)
            times.append(time.perf_counter() - t0)
        out["sizes"][str(n)] = {"seconds_per_query": float(np.median(times)),
                                "disk_bytes": int(n * dim * 2), "memory_bytes": int(desc.nbytes)}
        del desc, index
    return out
