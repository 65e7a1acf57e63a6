"""``a2pm bench alignment``: where a localization bench's errors come from.

For a map and the ``--details`` rows of ``a2pm bench localize`` on it: the database cameras
against the truth after the protocol's similarity fit of their centres (the map's own
accuracy, which no query can beat), how well those centres determine the fit (their
singular values: nearly collinear centres leave the rotation about their line loose),
and the queries' errors under that fit and, as a diagnostic, under a fit whose rotation is
the chordal mean of the database cameras' rotation offsets (scale and translation then
from the centres).  Largest reconstruction only; one scene (one ``cameras.jsonl``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["bench_alignment"]


def _rotation_fit(est: np.ndarray, gt: np.ndarray, offsets) -> tuple[float, np.ndarray,
                                                                      np.ndarray]:
    U, _, Vt = np.linalg.svd(sum(offsets))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a = (R @ est.T).T
    s = float(np.sum((a - a.mean(0)) * (gt - gt.mean(0))) / np.sum((a - a.mean(0)) ** 2))
    return s, R, gt.mean(0) - s * a.mean(0)


def _errors(fit, C: np.ndarray, R_est: np.ndarray, cam) -> tuple[float, float]:
    from ..geometry import rotation_error_deg
    s, R, t = fit
    return (float(np.linalg.norm(s * R @ C + t - cam.center)),
            float(rotation_error_deg(R_est @ R.T, cam.R)))


def bench_alignment(map_path, cameras, details) -> dict:
    from ..geometry import rotation_error_deg
    from ..localize.maps import Map
    from ..sfm._io import read_camera_lines
    from ..sfm.reconstruction import umeyama
    the_map = Map.load(map_path)
    truth = {p.name: c for p, c in read_camera_lines(cameras).items()}
    rec = the_map.models[0]
    db = sorted((im for im in rec.images.values() if im.has_pose and Path(im.name).name in truth),
                key=lambda im: im.name)
    cams = [truth[Path(im.name).name] for im in db]
    est = np.array([im.projection_center() for im in db])
    gt = np.array([c.center for c in cams])
    rots = [im.cam_from_world().rotation.matrix() for im in db]
    fits = {"centres": umeyama(est, gt),
            "rotations": _rotation_fit(est, gt, [c.R.T @ R for c, R in zip(cams, rots)])}
    out = {"database_centres_singular_values": np.linalg.svd(gt - gt.mean(0))[1].tolist(),
           "fits_angle_deg": float(rotation_error_deg(fits["centres"][1], fits["rotations"][1])),
           "database": [], "queries": []}
    for im, cam, C, R in zip(db, cams, est, rots):
        row = {"name": im.name}
        for key, fit in fits.items():
            row[f"position_error_{key}_fit"], row[f"rotation_error_deg_{key}_fit"] = \
                _errors(fit, C, R, cam)
        out["database"].append(row)
    for line in Path(details).read_text(encoding="utf-8").splitlines():
        x = json.loads(line)
        if not x["localized"] or x["model"] != 0 or Path(x["name"]).name not in truth:
            continue
        R = np.array(x["cam_from_world"]["R"])
        C = -R.T @ np.array(x["cam_from_world"]["t"])
        row = {"name": x["name"],
               "relative_rotation_error_deg": x.get("relative_rotation_error_deg")}
        for key, fit in fits.items():
            row[f"position_error_{key}_fit"], row[f"rotation_error_deg_{key}_fit"] = \
                _errors(fit, C, R, truth[Path(x["name"]).name])
        out["queries"].append(row)
    for part in ("database", "queries"):
        for key in ("position_error_centres_fit", "rotation_error_deg_centres_fit",
                    "position_error_rotations_fit", "rotation_error_deg_rotations_fit"):
            vals = [r[key] for r in out[part]]
            out[f"{part}_{key}_median"] = float(np.median(vals)) if vals else None
    return out
