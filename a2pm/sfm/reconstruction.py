"""Step 5: mapping with pycolmap (incremental, or global: GLOMAP), the model, ``summary.json``.

The largest model COLMAP builds is written (COLMAP binary) to ``OUT_DIR/model``.
With ground-truth poses (``cameras.jsonl`` giving R and t), the registered
cameras' centres are aligned to the truth by a similarity (Umeyama's closed form
on all of them, no RANSAC) and the median position error (the file's units) and
rotation error (degrees) are reported.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError
from ..geometry import rotation_error_deg
from ..atomic import TMP_PREFIX, atomic_path, write_text_atomic
from ._io import Camera

__all__ = ["default_conf", "main", "check_conf", "map_database", "incremental_mapping",
           "global_mapping", "umeyama", "summarize", "SUMMARY_KEYS", "METHODS", "GLOBAL_OPTIONS"]

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("n_images", "n_registered", "n_points3d", "mean_reprojection_error_px",
                "mean_track_length", "n_pairs", "seconds")

METHODS = ("incremental", "global")

default_conf = {
    # "incremental": COLMAP's incremental mapper; "global": pycolmap's global mapper (GLOMAP:
    # rotation averaging over the verified pairs, global positioning, bundle adjustment),
    # with GLOBAL_OPTIONS.  Measured on temple-ring (docs/localization.md), the same
    # databases: its 8 even views (45-79 deg steps, ~3-view tracks), incremental 7 views
    # registered, 8-142 deg off after the similarity fit, global all 8, 0.1-1.3 % of the
    # extent and 0.3-2.0 deg; its 16 views, incremental 0.1-0.5 % / 0.1-0.7 deg, global
    # 0.1-0.4 % / 0.1-0.5 deg.  Choice: incremental stays the default (the Strecha maps and
    # figures are built with it; global was not measured there)
    "method": "incremental",
    # choice: COLMAP's 10 would drop the small sets a test or a backend may send; 3 views
    # are the fewest that make a model worth aligning
    "min_model_size": 3,
    # inlier matches for a pair to count; None: the method's, COLMAP's 15 for incremental,
    # GLOBAL_OPTIONS' for global
    "min_num_matches": None,
    "refine_intrinsics": None,  # None: only when --cameras does not give K (COLMAP refines f, k)
    "random_seed": 0,        # choice: the same database gives the same model
    "num_threads": -1,       # COLMAP default: every core
    # pycolmap.IncrementalPipelineOptions (global: GlobalPipelineOptions) overrides by
    # attribute path, e.g. {"mapper.init_min_tri_angle": 8}; choice: none, COLMAP's defaults
    "options": {},
}


#: a2pm's settings of the global mapper (paths into pycolmap's GlobalPipelineOptions), under
#: ``options``; choice, measured on temple-ring (docs/localization.md): at GLOMAP's own 15
#: matches and 1 deg its 16 views come out 1.8-47 % of the extent and 11-69 deg off (its 27
#: pairs of 15-29 inliers are all wrong, 32-176 deg), at 30 matches and 0.25 deg 0.1-0.4 %
#: / 0.1-0.5 deg; its 8 even views 0.6-7.8 % / 1.2-11.6 deg at 1 deg (view 0003 off),
#: 0.1-1.3 % / 0.3-2.0 deg at 0.25 deg.  1 deg is 26 px at that camera's focal length
#: (1520 px), 0.25 deg 6.6 px
GLOBAL_OPTIONS = {"min_num_matches": 30, "mapper.max_angular_reproj_error_deg": 0.25}

INCREMENTAL_MIN_NUM_MATCHES = 15  # COLMAP's default


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (s, R, t) minimising sum |s R src_i + t - dst_i|^2 (Umeyama 1991)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def _pose_errors(rec, cameras: Mapping[str, Camera]) -> dict:
    images = [im for im in rec.images.values() if im.has_pose and im.name in cameras
              and cameras[im.name].R is not None]
    if len(images) < 3:
        return {}
    est = np.array([im.projection_center() for im in images])
    gt = np.array([cameras[im.name].center for im in images])
    s, R, t = umeyama(est, gt)
    pos = np.linalg.norm((s * (R @ est.T)).T + t - gt, axis=1)
    rot = [rotation_error_deg(im.cam_from_world().rotation.matrix() @ R.T, cameras[im.name].R)
           for im in images]
    return {"position_error_median": float(np.median(pos)),
            "rotation_error_median_deg": float(np.median(rot))}


def summarize(rec, n_images: int, n_pairs: int, seconds: float,
              cameras: Mapping[str, Camera] | None = None) -> dict:
    """The ``summary.json`` document of a model (``rec`` None: nothing registered)."""
    out = {"n_images": n_images, "n_registered": 0, "n_points3d": 0,
           "mean_reprojection_error_px": None, "mean_track_length": None,
           "n_pairs": n_pairs, "seconds": round(float(seconds), 3)}
    if rec is not None and rec.num_reg_images() > 0:
        out.update(n_registered=int(rec.num_reg_images()), n_points3d=int(rec.num_points3D()))
        if rec.num_points3D():
            out.update(mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
                       mean_track_length=float(rec.compute_mean_track_length()))
    has_truth = bool(cameras) and all(c.R is not None for c in cameras.values())
    if has_truth:
        errors = _pose_errors(rec, cameras) if rec is not None else {}
        out["position_error_median"] = errors.get("position_error_median")
        out["rotation_error_median_deg"] = errors.get("rotation_error_median_deg")
        out["registered_names"] = sorted(im.name for im in rec.images.values()
                                         if im.has_pose) if rec is not None else []
    return out


def _set_option(options, path: str, value) -> None:
    *parents, leaf = path.split(".")
    target = options
    try:
        for name in parents:
            target = getattr(target, name)
        if not hasattr(target, leaf) or leaf.startswith("_"):
            raise AttributeError(leaf)
        setattr(target, leaf, value)
    except (AttributeError, TypeError) as exc:
        raise ConfigError(f"mapping option {path!r}={value!r}: not a setting of pycolmap's "
                          f"{type(options).__name__} ({exc})", field="mapping") from None


def main(conf: Mapping | None, out_dir: str | os.PathLike, images_dir: str | os.PathLike,
         known_intrinsics: bool):
    """Map ``OUT_DIR/database.db``; write the largest model to ``OUT_DIR/model``.  Returns
    that :class:`pycolmap.Reconstruction`, or None when nothing was registered."""
    out_dir = Path(out_dir)
    models = map_database(conf, out_dir, images_dir, known_intrinsics)
    best = models[0] if models else None
    if best is None:
        if (out_dir / "model").is_dir():  # an earlier run's: not this database's model
            shutil.rmtree(out_dir / "model")
        return None
    with atomic_path(out_dir / "model") as tmp:
        tmp.mkdir()
        best.write(tmp)
    return best


def check_conf(conf: Mapping | None) -> dict:
    """``conf`` over :data:`default_conf`, checked without mapping anything (the method and
    every pycolmap option path), so that a bad setting is refused before the matching."""
    import pycolmap

    conf = merge_conf(default_conf, conf, owner="sfm reconstruction")
    if conf["method"] not in METHODS:
        raise ConfigError(f"mapping method must be one of {', '.join(METHODS)}, got "
                          f"{conf['method']!r}", field="mapping")
    _mapper_options(pycolmap, conf, conf["method"], known_intrinsics=True)
    return conf


def map_database(conf: Mapping | None, out_dir: str | os.PathLike,
                 images_dir: str | os.PathLike, known_intrinsics: bool) -> list:
    """Map ``OUT_DIR/database.db`` with ``conf["method"]``: every model built (disconnected
    scenes make several) with an image registered, largest first; nothing is written."""
    conf = check_conf(conf)
    run = global_mapping if conf["method"] == "global" else incremental_mapping
    return run(conf, out_dir, images_dir, known_intrinsics)


def _largest_first(models) -> list:
    # sorted() is stable: of equal sizes the first COLMAP made comes first (max() took it)
    return sorted((r for r in models.values() if r.num_reg_images() > 0),
                  key=lambda r: -r.num_reg_images())


def _without_panoramic(pycolmap, database: Path, copy: Path) -> Path:
    """``database`` copied to ``copy`` with its PANORAMIC pairs (no baseline, see
    :mod:`a2pm.sfm.colmap`) set DEGENERATE, so that the global mapper leaves them out.
    Why: given temple-ring's one such pair (one camera twice) it places the 8 even views
    0.5-2.4 deg off (median 1.9), without it 0.3-2.0 deg (median 0.6); COLMAP's incremental
    mapper takes the pair's matches for tracks (it registers the second image from the first
    one's points; measured: the same models with and without the label) and is given the
    database as written."""
    shutil.copyfile(database, copy)
    conf = pycolmap.TwoViewGeometryConfiguration
    db = pycolmap.Database.open(str(copy))
    try:
        for pair_id, tvg in zip(*db.read_two_view_geometries()):
            if tvg.config == conf.PANORAMIC:
                tvg.config = conf.DEGENERATE
                db.update_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), tvg)
    finally:
        db.close()
    return copy


def _mapper_options(pycolmap, conf: Mapping, method: str, known_intrinsics: bool):
    """pycolmap's options of ``method`` from ``conf``: GLOBAL_OPTIONS (global) or COLMAP's 15
    matches a pair (incremental) unless ``conf`` says otherwise, ``options`` applied last."""
    refine = (not known_intrinsics) if conf["refine_intrinsics"] is None else conf["refine_intrinsics"]
    if method == "global":
        options = pycolmap.GlobalPipelineOptions()
        for path, value in GLOBAL_OPTIONS.items():
            _set_option(options, path, value)
        ba = options.mapper.bundle_adjustment
        ba.refine_focal_length = ba.refine_extra_params = refine
        ba.refine_principal_point = False
    else:
        options = pycolmap.IncrementalPipelineOptions()
        options.min_num_matches = INCREMENTAL_MIN_NUM_MATCHES
        options.ba_refine_focal_length = options.ba_refine_extra_params = refine
        options.ba_refine_principal_point = False
        options.extract_colors = False
    options.min_model_size = conf["min_model_size"]
    if conf["min_num_matches"] is not None:
        options.min_num_matches = conf["min_num_matches"]
    options.num_threads = conf["num_threads"]
    options.random_seed = conf["random_seed"]
    for path, value in dict(conf["options"]).items():
        _set_option(options, path, value)
    return options


def global_mapping(conf: Mapping | None, out_dir: str | os.PathLike,
                   images_dir: str | os.PathLike, known_intrinsics: bool) -> list:
    """As :func:`incremental_mapping`, with pycolmap's global mapper (GLOMAP); ``options``
    are paths into pycolmap's ``GlobalPipelineOptions``."""
    import pycolmap

    conf = merge_conf(default_conf, conf, owner="sfm reconstruction")
    out_dir = Path(out_dir)
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.INFO) else 2
    options = _mapper_options(pycolmap, conf, "global", known_intrinsics)
    with tempfile.TemporaryDirectory(prefix=TMP_PREFIX + "mapping.", dir=out_dir) as scratch:
        database = _without_panoramic(pycolmap, out_dir / "database.db",
                                      Path(scratch) / "database.db")
        models = pycolmap.global_mapping(database, Path(images_dir), Path(scratch), options)
    return _largest_first(models)


def incremental_mapping(conf: Mapping | None, out_dir: str | os.PathLike,
                        images_dir: str | os.PathLike, known_intrinsics: bool) -> list:
    """Map ``OUT_DIR/database.db`` with COLMAP's incremental mapper: every model it builds
    (disconnected scenes make several) with an image registered, largest first; nothing
    is written."""
    import pycolmap

    conf = merge_conf(default_conf, conf, owner="sfm reconstruction")
    out_dir = Path(out_dir)
    # COLMAP logs every step to stderr; keep its errors only unless we log progress (-v)
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.INFO) else 2
    options = _mapper_options(pycolmap, conf, "incremental", known_intrinsics)
    with tempfile.TemporaryDirectory(prefix=TMP_PREFIX + "mapping.", dir=out_dir) as scratch:
        models = pycolmap.incremental_mapping(out_dir / "database.db", Path(images_dir),
                                              Path(scratch), options)
    return _largest_first(models)


def write_summary(out_dir: Path, summary: dict) -> None:
    write_text_atomic(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
