"""Step 4a: the COLMAP database (``OUT_DIR/database.db``), written with pycolmap.

Cameras (``PINHOLE`` from a known K; else ``SIMPLE_RADIAL`` with COLMAP's prior
focal length of 1.2 x the longer side, one camera per image size), a trivial rig
per camera and a frame per image (COLMAP >= 3.12 maps frames), images,
keypoints (COLMAP's pixel convention: the top-left corner at (0, 0), so ours
+ 0.5), raw matches, and two-view geometries: the pair's estimated E (calibrated,
with its relative pose) or F (uncalibrated) and its inlier matches.  An E pair whose
inliers its rotation alone explains (no baseline: one camera twice, or turned on a
tripod) is written as COLMAP classifies it, ``PANORAMIC``, with that rotation and no
translation: its E's translation is arbitrary.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from ..atomic import atomic_path
from ._io import Camera, PairRecord
from .merge import Merged

__all__ = ["write_database", "camera_groups"]

COLMAP_OFFSET = 0.5  # COLMAP's keypoints: the top-left pixel's corner at (0, 0)
PRIOR_FOCAL_FACTOR = 1.2  # COLMAP's default focal length prior (ImageReaderOptions)
# COLMAP's two-view classification (TwoViewGeometryOptions): ransac.max_error 4 px and
# max_H_inlier_ratio 0.8, here for the homography of the pair's own rotation, K1 R K0^-1
NO_BASELINE_MAX_ERROR_PX = 4.0
NO_BASELINE_MIN_RATIO = 0.8


def camera_groups(names: Sequence[str], sizes: Mapping[str, tuple[int, int]],
                  cameras: Mapping[str, Camera] | None) -> tuple[list[dict], dict[str, int]]:
    """The distinct cameras (by size and K) and each image's index among them."""
    groups: list[dict] = []
    key_to_index: dict[tuple, int] = {}
    of: dict[str, int] = {}
    for name in names:
        w, h = sizes[name]
        K = None if not cameras else np.asarray(cameras[name].K, dtype=np.float64)
        key = (w, h) if K is None else (w, h, *np.round(K[:2].ravel(), 6))
        if key not in key_to_index:
            key_to_index[key] = len(groups)
            groups.append({"width": w, "height": h, "K": K})
        of[name] = key_to_index[key]
    return groups, of


def _camera(pycolmap, group: dict):
    w, h, K = group["width"], group["height"], group["K"]
    if K is not None:
        cam = pycolmap.Camera.create_from_model_name(0, "PINHOLE", float(K[0, 0]), w, h)
        cam.params = [K[0, 0], K[1, 1], K[0, 2] + COLMAP_OFFSET, K[1, 2] + COLMAP_OFFSET]
        cam.has_prior_focal_length = True
    else:
        cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL",
                                                     PRIOR_FOCAL_FACTOR * max(w, h), w, h)
        cam.has_prior_focal_length = False
    return cam


def _rotation_homography(rec: PairRecord, K0, K1) -> np.ndarray | None:
    """The homography of an E pair's rotation alone (K1 R K0^-1, our pixel convention) when
    it puts at least ``NO_BASELINE_MIN_RATIO`` of the pair's inliers within
    ``NO_BASELINE_MAX_ERROR_PX`` of their match: the pair has no baseline.  Else None.

    Why: on temple-ring 0001 and 0011 are one camera; PoseLib verifies that pair as a full E
    (1711 inliers) with an arbitrary translation, and the global mapper given it places the
    8 even views 0.5-2.4 deg off, 0.3-2.0 deg without it (docs/localization.md); of the
    other 119 pairs of its 16 views, none has more than 0.21 of its inliers within 4 px."""
    if rec.model != "E" or rec.R is None or K0 is None or K1 is None:
        return None
    inl = np.asarray(rec.inliers, bool)
    p0, p1 = np.asarray(rec.points0)[inl], np.asarray(rec.points1)[inl]
    if not len(p0):
        return None
    H = np.asarray(K1, np.float64) @ np.asarray(rec.R, np.float64) @ np.linalg.inv(K0)
    q = np.c_[p0, np.ones(len(p0))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(q[:, :2] / q[:, 2:] - p1, axis=1)
    ratio = np.count_nonzero(err < NO_BASELINE_MAX_ERROR_PX) / len(p0)
    return H if ratio >= NO_BASELINE_MIN_RATIO else None


def _two_view_geometry(pycolmap, rec: PairRecord, inlier_matches: np.ndarray,
                       K0=None, K1=None):
    conf = pycolmap.TwoViewGeometryConfiguration
    tvg = pycolmap.TwoViewGeometry()
    tvg.inlier_matches = inlier_matches.astype(np.uint32)
    H = _rotation_homography(rec, K0, K1)
    if H is not None:
        shift = np.array([[1, 0, COLMAP_OFFSET], [0, 1, COLMAP_OFFSET], [0, 0, 1.0]])
        tvg.config = conf.PANORAMIC
        tvg.E = np.asarray(rec.E, dtype=np.float64)
        tvg.F = np.asarray(rec.F, dtype=np.float64)
        tvg.H = shift @ H @ np.linalg.inv(shift)  # in COLMAP's pixels
        tvg.cam2_from_cam1 = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.asarray(rec.R, dtype=np.float64)), np.zeros((3, 1)))
    elif rec.model == "E":
        tvg.config = conf.CALIBRATED
        tvg.E = np.asarray(rec.E, dtype=np.float64)
        tvg.F = np.asarray(rec.F, dtype=np.float64)
        tvg.cam2_from_cam1 = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.asarray(rec.R, dtype=np.float64)),
            np.asarray(rec.t, dtype=np.float64).reshape(3, 1))
    else:
        tvg.config = conf.UNCALIBRATED
        tvg.F = np.asarray(rec.F, dtype=np.float64)
    return tvg


def write_database(path: str | os.PathLike, names: Sequence[str],
                   sizes: Mapping[str, tuple[int, int]], merged: Merged,
                   records: Sequence[PairRecord],
                   cameras: Mapping[str, Camera] | None = None) -> dict:
    """Write the database to ``path`` (a temporary file renamed into place).  Returns the
    counts written: ``images``, ``cameras``, ``keypoints``, ``matches``, ``inlier_matches``,
    ``verified_pairs``, and ``image_ids`` (name -> id)."""
    import pycolmap

    groups, of = camera_groups(names, sizes, cameras)
    counts = {"images": 0, "cameras": len(groups), "keypoints": 0, "matches": 0,
              "inlier_matches": 0, "verified_pairs": 0}
    image_ids: dict[str, int] = {}
    with atomic_path(path, suffix=".db") as tmp:
        db = pycolmap.Database.open(str(tmp))
        try:
            camera_ids, rig_ids = [], []
            for group in groups:
                cid = db.write_camera(_camera(pycolmap, group))
                rig = pycolmap.Rig()
                rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid))
                camera_ids.append(cid)
                rig_ids.append(db.write_rig(rig))
            for name in names:
                g = of[name]
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_ids[g]))
                frame = pycolmap.Frame()
                frame.rig_id = rig_ids[g]
                frame.add_data_id(pycolmap.data_t(
                    pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_ids[g]), image_id))
                db.write_frame(frame)
                image_ids[name] = image_id
                kps = np.asarray(merged.keypoints.get(name, np.zeros((0, 2))), dtype=np.float64)
                db.write_keypoints(image_id, (kps + COLMAP_OFFSET).astype(np.float32))
                counts["images"] += 1
                counts["keypoints"] += len(kps)
            for rec in records:
                pair = merged.pairs[(rec.name0, rec.name1)]
                id0, id1 = image_ids[rec.name0], image_ids[rec.name1]
                db.write_matches(id0, id1, pair.matches.astype(np.uint32))
                counts["matches"] += len(pair.matches)
                inl = pair.matches[pair.inliers]
                if rec.model in ("E", "F") and len(inl):
                    c0, c1 = ((cameras or {}).get(n) for n in (rec.name0, rec.name1))
                    K0, K1 = (None if c is None else c.K for c in (c0, c1))
                    db.write_two_view_geometry(id0, id1,
                                               _two_view_geometry(pycolmap, rec, inl, K0, K1))
                    counts["inlier_matches"] += len(inl)
                    counts["verified_pairs"] += 1
        finally:
            db.close()
    counts["image_ids"] = image_ids
    return counts
