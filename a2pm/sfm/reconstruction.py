"""Step 5: incremental mapping with pycolmap, the model, ``summary.json``.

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
from ._io import TMP_PREFIX, Camera, atomic_path, atomic_write_text

__all__ = ["default_conf", "main", "incremental_mapping", "umeyama", "summarize",
           "SUMMARY_KEYS"]

log = logging.getLogger(__name__)

SUMMARY_KEYS = ("n_images", "n_registered", "n_points3d", "mean_reprojection_error_px",
                "mean_track_length", "n_pairs", "seconds")

default_conf = {
    # choice: COLMAP's 10 would drop the small sets a test or a backend may send; 3 views
    # are the fewest that make a model worth aligning
    "min_model_size": 3,
    "min_num_matches": 15,   # COLMAP default: inlier matches for a pair to count
    "refine_intrinsics": None,  # None: only when --cameras does not give K (COLMAP refines f, k)
    "random_seed": 0,        # choice: the same database gives the same model
    "num_threads": -1,       # COLMAP default: every core
    # pycolmap.IncrementalPipelineOptions overrides by attribute path, e.g.
    # {"mapper.init_min_tri_angle": 8}; choice: none, COLMAP's defaults
    "options": {},
}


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
                          f"IncrementalPipelineOptions ({exc})", field="mapping") from None


def main(conf: Mapping | None, out_dir: str | os.PathLike, images_dir: str | os.PathLike,
         known_intrinsics: bool):
    """Map ``OUT_DIR/database.db``; write the largest model to ``OUT_DIR/model``.  Returns
    that :class:`pycolmap.Reconstruction`, or None when nothing was registered."""
    out_dir = Path(out_dir)
    models = incremental_mapping(conf, out_dir, images_dir, known_intrinsics)
    best = models[0] if models else None
    if best is None:
        if (out_dir / "model").is_dir():  # an earlier run's: not this database's model
            shutil.rmtree(out_dir / "model")
        return None
    with atomic_path(out_dir / "model") as tmp:
        tmp.mkdir()
        best.write(tmp)
    return best


def incremental_mapping(conf: Mapping | None, out_dir: str | os.PathLike,
                        images_dir: str | os.PathLike, known_intrinsics: bool) -> list:
    """Map ``OUT_DIR/database.db``: every model COLMAP builds (disconnected scenes make
    several) with an image registered, largest first; nothing is written."""
    import pycolmap

    conf = merge_conf(default_conf, conf, owner="sfm reconstruction")
    out_dir = Path(out_dir)
    # COLMAP logs every step to stderr; keep its errors only unless we log progress (-v)
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.INFO) else 2
    refine = (not known_intrinsics) if conf["refine_intrinsics"] is None else conf["refine_intrinsics"]
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = conf["min_model_size"]
    options.min_num_matches = conf["min_num_matches"]
    options.num_threads = conf["num_threads"]
    options.random_seed = conf["random_seed"]
    options.ba_refine_focal_length = refine
    options.ba_refine_extra_params = refine
    options.ba_refine_principal_point = False
    options.extract_colors = False
    for path, value in dict(conf["options"]).items():
        _set_option(options, path, value)
    with tempfile.TemporaryDirectory(prefix=TMP_PREFIX + "mapping.", dir=out_dir) as scratch:
        models = pycolmap.incremental_mapping(out_dir / "database.db", Path(images_dir),
                                              Path(scratch), options)
    # sorted() is stable: of equal sizes the first COLMAP made comes first (max() took it)
    return sorted((r for r in models.values() if r.num_reg_images() > 0),
                  key=lambda r: -r.num_reg_images())


def write_summary(out_dir: Path, summary: dict) -> None:
    atomic_write_text(Path(out_dir) / "summary.json", json.dumps(summary, indent=1) + "\n")
