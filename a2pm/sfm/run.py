"""``match_pairs`` and ``sfm``: the steps of :mod:`a2pm.sfm` in order, as the commands run them.

``conf`` (merged with :data:`default_conf`, or a preset's name from :data:`presets`):

- ``area``, ``matcher``, ``size``, ``matcher_conf``: the matching (as
  :meth:`a2pm.pipeline.Pipeline.match`);
- ``rotations``, ``rotation_min_inliers``: the in-plane turns of a pair's second image
  tried when upright matching verifies fewer than ``rotation_min_inliers`` matches
  (:func:`a2pm.sfm.match.match_rotated`);
- ``estimator``, ``estimator_threshold``: the pair verification (None: the pipeline's,
  MAGSAC++ at 0.5 px for E);
- ``grid_px``: the keypoint merge grid (:mod:`a2pm.sfm.merge`);
- ``mapping``: overrides of :data:`a2pm.sfm.reconstruction.default_conf`.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import merge_conf
from ..errors import ConfigError, InputError
from . import export, pairs as pairs_step, reconstruction
from ._io import PairStore, cameras_digest, check_settings, read_cameras
from .engines import ENGINES, LocalEngine, ServerEngine
from .match import check_options, check_rotations, image_size

__all__ = ["default_conf", "presets", "resolve_conf", "match_pairs", "sfm"]

log = logging.getLogger(__name__)

default_conf = {
    # choice: plain matching registers all of fountain-P11 as DMESA does, in half the time
    # (docs/sfm.md); area="dmesa" is a preset
    "area": "none",
    # choice, measured on fountain-P11 (docs/sfm.md): ALIKED+LightGlue is better than
    # XFeat+LighterGlue on every accuracy column (position error 2.7 vs 4.3 mm, reprojection
    # error 0.39 vs 0.74 px, tracks 5.8 vs 4.0 long) in the same time; the pipeline's XFeat*
    # (semi-dense: its keypoints move from pair to pair) gives 3.6-view tracks and 10x the
    # rotation error (0.57 deg)
    "matcher": "aliked_lightglue",
    "size": 1024,         # choice: the longer side SfM images are matched at (hloc: 1024-1600)
    # overrides of the point matcher's default_conf; choice, measured on fountain-P11 with
    # xfeat_lighterglue at 1024 (docs/sfm.md): 2048 keypoints instead of XFeat's 4096 give the
    # same camera positions (4.3 mm median either way) 3.3x faster, LighterGlue's cost being
    # quadratic in the keypoints; ALIKED+LightGlue's own default is 2048 too
    "matcher_conf": {"max_keypoints": 2048},
    # choice: upright only, [0]; [0, 180] (or [0, 90, 180, 270]) matches a pair again with its
    # second image turned when upright it verifies fewer than rotation_min_inliers matches:
    # for sets shot at several camera rolls with a matcher that is not rotation invariant
    # (ALIKED, XFeat).  Measured on temple-ring (docs/localization.md): its views 0012-0016
    # are rolled 180 deg against 0001-0011, and upright ALIKED+LightGlue finds 0 correct
    # matches across (0005-0013, 25 deg apart on the ring: 17 matches, 0 correct; turned:
    # 1107, 977 correct).  Not the default: every pair that fails upright (on an exhaustive
    # set, most) costs one match more per extra angle
    "rotations": [0],
    "rotation_min_inliers": 15,  # COLMAP's min_num_matches: a pair the mapper would use
    # the pair verification, as Pipeline.match takes it; None: the pipeline's (MAGSAC++, E at
    # 0.5 px of the matching size: SPEC 7), kept as the default (the Strecha maps are built
    # with it).  "poselib" (LO-RANSAC, 1 px) registers all 8 temple-ring database views in one
    # model where MAGSAC++ at 0.5 px leaves three models of 3 (docs/localization.md): on that
    # narrow-angle camera (f = 1520 px at 640 px, matched at 1024) MAGSAC++'s inliers are
    # half of the matches within 1 px of the true epipolar lines, too few shared tracks
    "estimator": None,
    "estimator_threshold": None,
    "grid_px": 1.0,       # see a2pm.sfm.merge
    "mapping": {},        # see a2pm.sfm.reconstruction.default_conf
}

#: named presets (hloc style): ``conf="dmesa"`` or ``--preset dmesa``
presets: dict[str, dict[str, Any]] = {
    "default": {},
    "xfeat": {"matcher": "xfeat_lighterglue"},
    "dmesa": {"area": "dmesa"},
    "dmesa-xfeat": {"area": "dmesa", "matcher": "xfeat_lighterglue"},
    "fast": {"matcher": "xfeat_lighterglue", "size": 640},
}


def resolve_conf(conf: str | Mapping | None = None, **overrides) -> Mapping[str, Any]:
    """A preset by name or a dict of overrides, then ``overrides`` (None values ignored)."""
    if isinstance(conf, str):
        if conf not in presets:
            raise ConfigError(f"unknown preset {conf!r}; allowed: {', '.join(presets)}",
                              field="preset")
        conf = presets[conf]
    merged = {k: dict(v) if isinstance(v, Mapping) else v for k, v in (conf or {}).items()}
    merged.update({k: v for k, v in overrides.items() if v is not None})
    out = merge_conf(default_conf, merged, owner="sfm")
    reconstruction.check_conf(out["mapping"])  # before any matching
    return out


def _prepare(conf, images, out, cameras, pairs, exhaustive, sequential, retrieval, overwrite):
    """Everything checked and the folder claimed before any matching (bad input writes
    nothing).  The pairs that need no features are chosen here; ``used``: the images the
    per-image step must prepare (every image with ``retrieval``)."""
    images, out = Path(images), Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder", field="out")
    names = pairs_step.list_images(images)
    fixed = pairs_step.select(names, pairs, exhaustive, sequential, retrieval)
    used = names if retrieval is not None else sorted({n for p in fixed for n in p})
    sizes, skipped = _readable(images, used)
    used = [n for n in used if n not in skipped]
    fixed = [p for p in fixed if p[0] not in skipped and p[1] not in skipped]
    if len(used) < 2 or (not fixed and retrieval is None):
        raise InputError(f"--images: {len(used)} readable image(s) left to pair in {images}"
                         + "".join(f"; skipped {n}: {why}" for n, why in list(skipped.items())[:5]),
                         field="images")
    cams = read_cameras(cameras, images, used) if cameras else None
    for n in used if cams else ():
        if (cams[n].width, cams[n].height) != sizes[n]:
            raise InputError(f"--cameras: {n} is {cams[n].width}x{cams[n].height} in {cameras} "
                             f"but {sizes[n][0]}x{sizes[n][1]} on disk", field="cameras")
    options = {"area": conf["area"], "matcher": conf["matcher"], "size": conf["size"],
               "matcher_conf": dict(conf["matcher_conf"])}
    if conf["estimator"] is not None or conf["estimator_threshold"] is not None:
        # only then, so folders matched before the option stay valid
        from ..geometry import check_estimator
        options["estimator"] = conf["estimator"] or "opencv"
        options["estimator_threshold"] = conf["estimator_threshold"]
        check_estimator(options["estimator"], options["estimator_threshold"])
    check_options(options)
    settings = {**options, "grid_px": conf["grid_px"], "images": str(images.resolve()),
                "cameras": cameras_digest(cams)}
    rotations = check_rotations(conf["rotations"], conf["rotation_min_inliers"])
    if rotations != (0,):  # only then, so folders matched before the option stay valid
        settings.update(rotations=list(rotations),
                        rotation_min_inliers=conf["rotation_min_inliers"])
    check_settings(out, settings, overwrite)
    return images, out, fixed, used, sizes, cams, options, skipped


def _readable(images: Path, names) -> tuple[dict, dict]:
    """Each image's size from its header, and the images skipped, with the reason: a file
    that is not a readable image, or a second copy of an image already in the list (the
    same bytes: a pair of the two would have no baseline).  A warning names each one; the
    run goes on without them (a bad file among thousands must not end the run)."""
    import hashlib
    sizes, skipped, seen = {}, {}, {}
    for n in names:
        try:
            sizes[n] = image_size(images / n, n)
            digest = hashlib.blake2b((images / n).read_bytes(), digest_size=16).hexdigest()
        except (InputError, OSError) as exc:
            skipped[n] = exc.message if isinstance(exc, InputError) else str(exc)
            continue
        if digest in seen:
            skipped[n] = f"the same file content as {seen[digest]}"
        else:
            seen[digest] = n
    for n, why in skipped.items():
        log.warning("skipped image %s: %s", n, why)
    return sizes, skipped


def _engine(engine, conf, images, options, cams, server, address, workers, progress, pipeline,
            api_key):
    if engine not in ENGINES:
        raise ConfigError(f"unknown engine {engine!r}; allowed: {', '.join(ENGINES)}",
                          field="engine")
    rotations = tuple(conf["rotations"])
    if server and engine != "local":
        raise ConfigError("--server and --engine ray are two ways to match; give one",
                          field="engine")
    if address and engine != "ray":
        raise ConfigError("--address is the Ray cluster's: it needs --engine ray",
                          field="address")
    if server and rotations != (0,):
        raise ConfigError("rotations other than [0] match locally only (not with --server)",
                          field="rotations")
    if server and "estimator" in options:
        raise ConfigError("estimator: the local matching's only (not with --server)",
                          field="estimator")
    if server:
        return ServerEngine(server, images, options, cams, workers or 4, progress, api_key)
    if engine == "ray":
        from .ray_engine import RayEngine
        return RayEngine(images, options, cams, workers=workers, address=address,
                         rotations=rotations, rotation_min_inliers=conf["rotation_min_inliers"],
                         progress=progress)
    if pipeline is None:
        from ..cache import Cache
        from ..pipeline import Pipeline
        pipeline = Pipeline(cache=Cache())
    return LocalEngine(pipeline, images, options, cams, rotations, conf["rotation_min_inliers"],
                       progress)


def match_pairs(conf: str | Mapping | None, images: str | os.PathLike, out: str | os.PathLike,
                cameras: str | os.PathLike | None = None, pairs: str | os.PathLike | None = None,
                exhaustive: bool = False, sequential: int | None = None,
                retrieval: int | None = None, server: str | None = None,
                workers: int | None = None, engine: str = "local", address: str | None = None,
                overwrite: bool = False, progress: bool = True, pipeline=None,
                api_key: str | None = None, retrieval_conf: Mapping | None = None) -> dict:
    """Match the pairs of ``images`` into ``out``, then write ``database.db``,
    ``features.h5``, ``matches.h5`` and ``pairs.txt``.  Returns counts and timings.

    Pairs: every pair (``exhaustive``, the default), or the union of a ``pairs`` file's,
    each image with its next ``sequential`` and each image with its ``retrieval`` nearest
    by the retrieval descriptor.  The engine (:mod:`.engines`): this process (``local``),
    the service at ``server`` (``workers`` requests in flight), or a Ray cluster
    (``engine="ray"``, ``address``; ``workers`` actors).  First every image's own work,
    then the pairs, each stored as it finishes: killed at any moment, the same call again
    matches only the pairs not stored yet, and writes the same files."""
    t0 = time.perf_counter()
    conf = resolve_conf(conf)
    if engine == "ray" and not server:  # an unreachable cluster fails before any work
        from .ray_engine import check_reachable
        check_reachable(address)
    images, out, fixed, used, sizes, cams, options, skipped = _prepare(
        conf, images, out, cameras, pairs, exhaustive, sequential, retrieval, overwrite)
    store = PairStore(out)
    timings = {}
    with store.lock():
        runner = _engine(engine, conf, images, options, cams, server, address, workers,
                         progress, pipeline, api_key)
        try:
            pair_list, todo = fixed, [p for p in fixed if not store.has(*p)]
            t = time.perf_counter()
            if retrieval is not None:
                descriptors, bad = runner.prepare(used, descriptors=True)
                skipped.update(bad)
                nearest = pairs_step.retrieval_pairs(
                    {n: d for n, d in descriptors.items() if n not in bad}, retrieval,
                    {k: options[k] for k in ("matcher", "size")}, retrieval_conf)
                pair_list = pairs_step.union(fixed, nearest)
            elif todo and runner.name != "server":
                skipped.update(runner.prepare(sorted({n for p in todo for n in p}))[1])
            if "images" not in timings and runner.name != "server":
                timings["images"] = time.perf_counter() - t
            # an image that failed its own step (a file that does not decode) leaves with
            # its pairs, named in the answer; the rest go on
            pair_list = [p for p in pair_list if p[0] not in skipped and p[1] not in skipped]
            todo = [p for p in pair_list if not store.has(*p)]
            if len(todo) < len(pair_list):
                log.info("%d of %d pairs already matched in %s", len(pair_list) - len(todo),
                         len(pair_list), out)
            t = time.perf_counter()
            if todo:
                runner.match(todo, store)
            timings["pairs"] = time.perf_counter() - t
            workers = runner.stats()
        finally:
            runner.close()
    match_s = sum(timings.values())
    used = sorted({n for p in pair_list for n in p})
    scales = {n: conf["size"] / max(sizes[n]) for n in used}
    t = time.perf_counter()
    counts = export.main({"grid_px": conf["grid_px"]}, out, pair_list,
                         {n: sizes[n] for n in used}, scales, cams and {n: cams[n] for n in used})
    timings["export"] = time.perf_counter() - t
    return {"n_pairs": len(pair_list), "n_matched": len(todo),
            "n_skipped": len(pair_list) - len(todo), "match_seconds": match_s,
            "pairs_per_second": len(todo) / match_s if todo and match_s > 0 else None,
            "seconds": time.perf_counter() - t0, "timings": timings, "engine": runner.name,
            "workers": workers, "skipped_images": skipped,
            "intrinsics": cams and {n: cams[n] for n in used}, **counts}


def sfm(conf: str | Mapping | None, images: str | os.PathLike, out: str | os.PathLike,
        cameras: str | os.PathLike | None = None, **kwargs) -> dict:
    """:func:`match_pairs`, then pycolmap's incremental mapping; writes ``OUT_DIR/model``
    and ``OUT_DIR/summary.json`` and returns the summary."""
    t0 = time.perf_counter()
    conf = resolve_conf(conf)
    done = match_pairs(conf, images, out, cameras=cameras, **kwargs)
    cams = done["intrinsics"]
    t_map = time.perf_counter()
    model = reconstruction.main(conf["mapping"], out, images, known_intrinsics=cams is not None)
    mapping_s = time.perf_counter() - t_map
    summary = reconstruction.summarize(model, done["images"], done["n_pairs"],
                                       time.perf_counter() - t0, cams)
    summary["skipped_images"] = done["skipped_images"]  # name -> why
    # seconds per stage: images (per-image work), pairs, export, mapping
    summary["timings"] = {k: round(v, 3) for k, v in {**done["timings"],
                                                      "mapping": mapping_s}.items()}
    reconstruction.write_summary(Path(out), summary)
    if summary["n_registered"] == 0:
        print(f"a2pm sfm: no image was registered ({done['verified_pairs']} of "
              f"{done['n_pairs']} pairs verified); see {Path(out) / 'summary.json'}",
              file=sys.stderr)
    return summary
