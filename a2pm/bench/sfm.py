"""``a2pm bench sfm``: a2pm's SfM against COLMAP's own SIFT pipeline on sets with ground truth.

Each set is a folder holding ``images/`` and ``cameras.jsonl`` (K and the true pose R, t of
every image).  Both sides reconstruct the same images from exactly the same pairs, each in a
database of its own, and are judged the same way:

- **a2pm**: :func:`a2pm.sfm.match_pairs` (the pairs asked for, matched with ``conf``, on a
  fresh cache and a fresh :class:`~a2pm.pipeline.Pipeline`, so a cold run: model loading
  and every image's features are in the time), then the mapping of its ``database.db``.
  These are :func:`a2pm.sfm.sfm`'s own steps, called one by one so that each is timed and
  every model the mapper builds is counted (``sfm`` returns the largest only).
- **COLMAP**: pycolmap's SIFT at native size on the same images (one ``PINHOLE`` camera per
  image with its K from ``cameras.jsonl``, set as a2pm's database sets it), COLMAP's matching
  of the pairs of a2pm's ``pairs.txt`` only, with COLMAP's geometric verification (E, the
  focal lengths being known), all at COLMAP's defaults.
- **Mapping**, both: :func:`a2pm.sfm.reconstruction.map_database` with ``conf["mapping"]``
  and the intrinsics fixed: the same mapper (COLMAP's incremental one unless ``conf`` says
  otherwise) with the same options on either database.
- **Metrics**, both: :func:`a2pm.sfm.reconstruction.summarize` of the largest model against
  the truth (registered images, 3D points; the registered centres aligned to the true ones
  by a similarity, Umeyama, then the median position error in the truth's units and as a
  share of the scene's extent, the largest distance between two true camera centres, and
  the median rotation error in degrees), and the number of models built.
- **Seconds** per stage, wall time: a2pm ``extraction`` (``match_pairs``' per-image step,
  with the models' loading), ``matching`` (its pairs), ``export`` (the rest of
  ``match_pairs``: the checks before, the database and the h5 files after), ``mapping``;
  COLMAP ``extraction`` (with the camera update), ``matching`` (with the verification),
  ``mapping``.  ``ratio``: a2pm over
  COLMAP of the total seconds and of the median position error.

The pycolmap wheel has no CUDA (``pycolmap.has_cuda``): COLMAP runs on the CPU while a2pm
runs on its pipeline's device (each side's ``device`` in the result says which).
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError

__all__ = ["bench_sfm", "check_set"]

log = logging.getLogger(__name__)


def check_set(folder: str | Path, pair_kw: Mapping | None = None) -> dict:
    """A set folder checked without running anything: ``images/``, ``cameras.jsonl`` with
    K, R and t for every image, and a pairs file or sequential overlap that fits it.  Returns
    the image names and their cameras; raises :class:`~a2pm.errors.InputError` naming the
    folder and what is missing."""
    from ..sfm._io import read_cameras
    from ..sfm.pairs import list_images, select

    folder = Path(folder)
    images, cameras = folder / "images", folder / "cameras.jsonl"
    if not folder.is_dir():
        raise InputError(f"--data: no such folder: {folder}", field="data")
    for what, ok in (("images/ folder", images.is_dir()), ("cameras.jsonl", cameras.is_file())):
        if not ok:
            raise InputError(f"--data: {folder} has no {what} (a set needs images/ and "
                             "cameras.jsonl with K, R and t of every image)", field="data")
    names = list_images(images)
    cams = read_cameras(cameras, images, names)
    no_pose = [n for n in names if cams[n].R is None]
    if no_pose:
        raise InputError(f"--data: {cameras} gives no ground-truth pose (R, t) for "
                         f"{len(no_pose)} image(s), e.g. {no_pose[0]!r}", field="data")
    pair_kw = dict(pair_kw or {})
    select(names, pair_kw.get("pairs"), bool(pair_kw.get("exhaustive")),
           pair_kw.get("sequential"), pair_kw.get("retrieval"))
    return {"folder": folder, "images": images, "cameras_file": cameras, "names": names,
            "cameras": cams}


def bench_sfm(sets: Sequence[str | Path], conf=None, pair_kw: Mapping | None = None,
              work: str | Path | None = None, progress: bool = False) -> dict:
    """Run both sides on every set folder of ``sets`` (see the module's docstring).

    ``conf``: a2pm's SfM settings (a preset's name or overrides, :func:`a2pm.sfm.resolve_conf`);
    ``pair_kw``: the pairs, as :func:`a2pm.sfm.match_pairs` takes them (default
    ``{"exhaustive": True}``); ``work``: where the run folders are kept (default: a temporary
    folder, removed at the end).  Every set and setting is checked before any work."""
    from ..sfm.run import resolve_conf

    conf = resolve_conf(conf)
    pair_kw = {k: v for k, v in (pair_kw or {}).items() if v is not None and v is not False}
    unknown = set(pair_kw) - {"exhaustive", "sequential", "pairs", "retrieval"}
    if unknown:
        raise ConfigError(f"pairs: unknown {', '.join(sorted(unknown))} (allowed: exhaustive, "
                          "sequential, pairs, retrieval)", field="pairs")
    pair_kw = pair_kw or {"exhaustive": True}
    if not sets:
        raise InputError("--data: give at least one set folder", field="data")
    checked = [check_set(s, pair_kw) for s in sets]
    rows = []
    with tempfile.TemporaryDirectory(prefix="a2pm-bench-sfm-") as scratch:
        root = Path(work) if work is not None else Path(scratch)
        if root.exists() and not root.is_dir():
            raise InputError(f"--work: {root} exists and is not a folder", field="work")
        run_dirs = _run_dirs(root, [s["folder"] for s in checked])
        for s, run_dir in zip(checked, run_dirs):
            rows.append(_bench_set(s, conf, pair_kw, run_dir, progress))
    out = {"conf": _plain(conf), "pairs": {k: str(v) if isinstance(v, Path) else v
                                   for k, v in pair_kw.items()},
           "work": str(work) if work is not None else None, "sets": rows}
    if len(rows) > 1:
        out["mean"] = {side: _mean([r[side] for r in rows]) for side in ("a2pm", "colmap")}
        out["mean"]["ratio"] = _ratio(out["mean"]["a2pm"], out["mean"]["colmap"])
    return out


MARK = ".a2pm-bench-sfm"  # marks a run folder as this bench's, so a later run may replace it


def _run_dirs(root: Path, folders: list[Path]) -> list[Path]:
    """One run folder per set under ``root`` (named after the set), each checked before any
    work: a folder there that this bench did not make is refused, never removed."""
    out, seen = [], {}
    for folder in folders:
        name = folder.resolve().name
        seen[name] = seen.get(name, 0) + 1
        run_dir = root / (name if seen[name] == 1 else f"{name}-{seen[name]}")
        if run_dir.exists() and not (run_dir / MARK).is_file():
            raise InputError(f"--work: {run_dir} exists and was not made by a2pm bench sfm; "
                             "choose another --work", field="work")
        out.append(run_dir)
    return out


def _say(progress: bool, message: str) -> None:
    if progress:
        print(f"a2pm bench sfm: {message}", file=sys.stderr, flush=True)


def _bench_set(s: dict, conf, pair_kw: Mapping, run_dir: Path, progress: bool) -> dict:
    if run_dir.exists():  # this bench's folder of an earlier run: both sides start anew
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    (run_dir / MARK).touch()
    _say(progress, f"{s['folder']}: a2pm")
    a2pm_side = _run_a2pm(s, conf, pair_kw, run_dir / "a2pm", progress)
    pairs_file = run_dir / "a2pm" / "pairs.txt"
    pairs = [tuple(line.split()) for line in pairs_file.read_text().splitlines() if line.strip()]
    _say(progress, f"{s['folder']}: COLMAP, the same {len(pairs)} pairs")
    colmap_side = _run_colmap(s, conf, pairs_file, pairs, run_dir / "colmap")
    # the scene's extent: the largest distance between two true camera centres of the images
    # paired (all of the set's unless a pairs file leaves some out)
    used = sorted({n for p in pairs for n in p})
    centres = np.array([s["cameras"][n].center for n in used])
    extent = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=-1)))
    for side in (a2pm_side, colmap_side):
        err = side["position_error_median"]
        side["position_error_pct"] = None if err is None else 100.0 * err / extent
    # the pairs each database holds matches of (a2pm writes every listed pair, COLMAP too)
    matched = [side.pop("pair_set") for side in (a2pm_side, colmap_side)]
    a2pm_side["n_pairs_matched"], colmap_side["n_pairs_matched"] = map(len, matched)
    colmap_side["same_pairs"] = matched[0] == matched[1]
    return {"set": s["folder"].resolve().name, "path": str(s["folder"]), "n_images": len(used),
            "n_pairs": len(pairs), "extent": extent, "a2pm": a2pm_side, "colmap": colmap_side,
            "ratio": _ratio(a2pm_side, colmap_side)}


def _run_a2pm(s: dict, conf, pair_kw: Mapping, out_dir: Path, progress: bool) -> dict:
    from ..cache import Cache
    from ..pipeline import Pipeline
    from ..sfm import reconstruction
    from ..sfm.run import match_pairs

    # a fresh cache and pipeline per set: a cold run (models loaded, features extracted)
    cache = Cache(out_dir.parent / "a2pm-cache")
    pipeline = Pipeline(cache=cache)
    try:
        t0 = time.perf_counter()
        done = match_pairs(conf, s["images"], out_dir, cameras=s["cameras_file"],
                           progress=progress, pipeline=pipeline, **pair_kw)
        t1 = time.perf_counter()
        models = reconstruction.map_database(conf["mapping"], out_dir, s["images"],
                                             known_intrinsics=True)
        t2 = time.perf_counter()
    finally:
        cache.close()
    t = done["timings"]
    # extraction: the per-image step (every image's features, segmentation where the area
    # method needs it); export: the rest of match_pairs (the checks before, the files after)
    stages = {"extraction": t.get("images", 0.0), "matching": t["pairs"],
              "export": (t1 - t0) - t.get("images", 0.0) - t["pairs"], "mapping": t2 - t1}
    side = _side(models, done["images"], done["n_pairs"], stages, done["intrinsics"], out_dir)
    side.update(device=str(pipeline.device), verified_pairs=done["verified_pairs"],
                pair_set=_matched_pairs(out_dir / "database.db"))
    return side


def _run_colmap(s: dict, conf, pairs_file: Path, pairs: list, out_dir: Path) -> dict:
    import pycolmap

    from ..sfm import reconstruction
    from ..sfm.colmap import COLMAP_OFFSET

    out_dir.mkdir(parents=True)
    database = out_dir / "database.db"
    used = sorted({n for p in pairs for n in p})  # the images a2pm's database holds
    cams = {n: s["cameras"][n] for n in used}
    shutil.copyfile(pairs_file, out_dir / "pairs.txt")
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.INFO) else 2
    t0 = time.perf_counter()
    # SIFT at native size: max_image_size the longest side (COLMAP's own cap is 3200 px);
    # one camera per image, its K written in below before the matching needs it
    extraction = pycolmap.FeatureExtractionOptions(
        max_image_size=max(max(c.width, c.height) for c in cams.values()))
    pycolmap.extract_features(database, s["images"], image_names=used,
                              camera_mode=pycolmap.CameraMode.PER_IMAGE,
                              reader_options=pycolmap.ImageReaderOptions(camera_model="PINHOLE"),
                              extraction_options=extraction)
    # the known K as a2pm's database writer (a2pm.sfm.colmap) sets it: PINHOLE fx fy cx cy,
    # the principal point moved to COLMAP's pixel convention, the focal length a prior (so
    # the verification estimates E, and the mapper starts from it)
    db = pycolmap.Database.open(str(database))
    try:
        for image in db.read_all_images():
            K = cams[image.name].K
            cam = db.read_camera(image.camera_id)
            if (cam.width, cam.height) != (cams[image.name].width, cams[image.name].height):
                raise InputError(f"{image.name}: COLMAP read it as {cam.width}x{cam.height}, "
                                 f"{s['cameras_file']} says otherwise", field="data")
            cam.params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET]
            cam.has_prior_focal_length = True
            db.update_camera(cam)
        n_images = db.num_images()
    finally:
        db.close()
    t1 = time.perf_counter()
    # COLMAP's matcher on an imported pair list (the matches_importer's "pairs" mode), which
    # runs COLMAP's two-view geometric verification on each pair as it goes; COLMAP defaults
    pycolmap.match_image_pairs(
        database, pairing_options=pycolmap.ImportedPairingOptions(
            match_list_path=out_dir / "pairs.txt"))
    t2 = time.perf_counter()
    models = reconstruction.map_database(conf["mapping"], out_dir, s["images"],
                                         known_intrinsics=True)
    t3 = time.perf_counter()
    stages = {"extraction": t1 - t0, "matching": t2 - t1, "mapping": t3 - t2}
    db = pycolmap.Database.open(str(database))
    try:
        verified = int(db.num_verified_image_pairs())
    finally:
        db.close()
    side = _side(models, n_images, len(pairs), stages, cams, out_dir)
    side.update(device="cpu" if not pycolmap.has_cuda else "auto (a CUDA build)",
                verified_pairs=verified, pair_set=_matched_pairs(database))
    return side


def _side(models: list, n_images: int, n_pairs: int, stages: dict, cams, out_dir: Path) -> dict:
    """One side's figures from its models (largest first); its largest model is kept in
    ``OUT_DIR/model`` (not timed) for a look with COLMAP's viewer."""
    from ..sfm.reconstruction import summarize

    best = models[0] if models else None
    seconds = sum(stages.values())
    summary = summarize(best, n_images, n_pairs, seconds, cams)
    if best is not None:
        (out_dir / "model").mkdir()
        best.write(out_dir / "model")
    side = {k: v for k, v in summary.items() if k not in ("n_pairs", "seconds")}
    return {**side, "n_models": len(models), "stages": stages, "seconds": seconds}


def _matched_pairs(database: Path) -> list[list[str]]:
    """The pairs a database holds matches of (each as its two names, sorted)."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        ids, _ = db.read_all_matches()
    finally:
        db.close()
    return sorted(sorted(names[i] for i in pycolmap.pair_id_to_image_pair(p)) for p in ids)


def _plain(conf):
    """A resolved conf (read-only mappings) as plain dicts, for JSON."""
    return {k: _plain(v) for k, v in conf.items()} if isinstance(conf, Mapping) else conf


def _ratio(a: dict, c: dict) -> dict:
    def div(x, y):
        return None if x is None or not y else x / y
    return {"seconds": div(a["seconds"], c["seconds"]),
            "position_error": div(a["position_error_median"], c["position_error_median"])}


def _mean(sides: list[dict]) -> dict:
    """The mean over the sets of each figure (a missing one, e.g. no error with fewer than
    3 images registered, left out of its mean)."""
    def mean(values):
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None
    keys = ("n_images", "n_registered", "n_models", "n_points3d", "position_error_median",
            "position_error_pct", "rotation_error_median_deg", "seconds")
    out = {k: mean([s[k] for s in sides]) for k in keys}
    out["stages"] = {k: mean([s["stages"][k] for s in sides]) for k in sides[0]["stages"]}
    return out
