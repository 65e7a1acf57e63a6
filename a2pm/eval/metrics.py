"""Per-pair metrics by ground-truth kind, and their summaries over a set.

Per-pair functions take the matches in pixels of the ORIGINAL images, plus the
per-image resize scales of the protocol: robust models are fitted in the
resized frame (so thresholds are in pixels of the images the matcher saw, and
K is scaled with the image), then brought back to the original frame where the
ground truth lives.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..geometry import (estimate_fundamental, estimate_homography, estimate_pose, pose_auc,
                        pose_error_deg, scale_intrinsics, symmetric_epipolar_distance)
from ..point_matchers import Matches
from .area_truth import AreaTruth, box_grid
from .datasets import Pair

__all__ = ["pair_metrics", "summarize", "area_metrics", "area_summary", "MMA_THRESHOLDS", "AUC_THRESHOLDS"]

AUC_THRESHOLDS = (5, 10, 20)   # SPEC.md section 9
MMA_THRESHOLDS = (3, 5, 7)     # SPEC.md section 9
H_THRESHOLD_PX = 3.0           # choice: the usual RANSAC threshold of homography benchmarks
F_THRESHOLD_PX = 1.0           # SPEC.md section 6: F with MAGSAC++ at 1 px


def _resize_matrix(scale) -> np.ndarray:
    return scale_intrinsics(np.eye(3), scale)


def _resized(matches: Matches, s0, s1) -> tuple[np.ndarray, np.ndarray]:
    S0, S1 = _resize_matrix(s0), _resize_matrix(s1)
    return (matches.points0 * S0[[0, 1], [0, 1]] + S0[:2, 2],
            matches.points1 * S1[[0, 1], [0, 1]] + S1[:2, 2])


def _pose(pair: Pair, matches: Matches, s0, s1, est: dict) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    pose = estimate_pose(p0, p1, scale_intrinsics(pair.K0, s0), scale_intrinsics(pair.K1, s1),
                         **est)
    err_R, err_t = pose_error_deg(pose, pair.T_0to1)
    return {"err_R": err_R, "err_t": err_t, "err_pose": max(err_R, err_t),
            "n_inliers": 0 if pose is None else pose.n_inliers, "failed": pose is None}


def _rectified(pair: Pair, matches: Matches, s0, s1, est: dict) -> dict:
    out = _pose(pair, matches, s0, s1, est)
    dy = np.abs(matches.points0[:, 1] - matches.points1[:, 1])
    out["share_dy_lt1"] = float(np.mean(dy < 1.0)) if len(dy) else 0.0
    return out


def _homography(pair: Pair, matches: Matches, s0, s1, image0_size, est: dict) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    H, _ = estimate_homography(p0, p1, est["threshold_px"] or H_THRESHOLD_PX,
                               estimator=est["estimator"])
    if H is not None:
        H = np.linalg.inv(_resize_matrix(s1)) @ H @ _resize_matrix(s0)
    out = {"failed": H is None}
    if pair.points0 is not None:
        if H is None:
            out["transfer_px"] = math.inf
        else:
            proj = cv2.perspectiveTransform(pair.points0[None], H)[0]
            out["transfer_px"] = float(np.median(np.linalg.norm(proj - pair.points1, axis=1)))
    else:
        w, h = image0_size
        corners = np.array([[[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]]], dtype=np.float64)
        if H is None:
            out["corner_px"] = math.inf
        else:
            est = cv2.perspectiveTransform(corners, H)[0]
            gt = cv2.perspectiveTransform(corners, pair.H_0to1)[0]
            out["corner_px"] = float(np.mean(np.linalg.norm(est - gt, axis=1)))
    return out


def _fundamental(pair: Pair, matches: Matches, s0, s1, est: dict) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    F, _ = estimate_fundamental(p0, p1, est["threshold_px"] or F_THRESHOLD_PX,
                                estimator=est["estimator"])
    if F is None:
        return {"epi_px": math.inf, "failed": True}
    F = _resize_matrix(s1).T @ F @ _resize_matrix(s0)
    d = symmetric_epipolar_distance(F, pair.points0, pair.points1)
    return {"epi_px": float(np.median(d)), "failed": False}


def project_with_depth(pair: Pair, points0: np.ndarray, depth0: np.ndarray) -> np.ndarray:
    """Where image-0 pixels land in image 1 under depth0 and the true pose; NaN without depth."""
    h, w = depth0.shape
    u = np.clip(np.round(points0[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(points0[:, 1]).astype(int), 0, h - 1)
    z = depth0[v, u].astype(np.float64) / pair.depth_scale
    X0 = np.linalg.inv(pair.K0) @ np.vstack([points0[:, 0] * z, points0[:, 1] * z, z])
    X1 = pair.T_0to1[:3, :3] @ X0 + pair.T_0to1[:3, 3:4]
    x1 = pair.K1 @ X1
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (x1[:2] / x1[2]).T
    proj[(z <= 0) | (X1[2] <= 0)] = np.nan
    return proj


def depth_reprojection_error(pair: Pair, matches: Matches, depth0: np.ndarray) -> np.ndarray:
    """Pixel error of each match under depth0 and the true pose; NaN where depth is missing."""
    proj = project_with_depth(pair, matches.points0, depth0)
    return np.linalg.norm(proj - matches.points1, axis=1)


def _mma(pair: Pair, matches: Matches, depth0: np.ndarray) -> dict:
    err = depth_reprojection_error(pair, matches, depth0)
    valid = err[np.isfinite(err)]
    return {f"mma{t}": (float(np.mean(valid < t)) * 100.0 if len(valid) else 0.0)
            for t in MMA_THRESHOLDS}


def pair_metrics(pair: Pair, matches: Matches, s0, s1, image0_size, depth0=None,
                 estimator: str = "opencv", threshold_px: float | None = None) -> dict:
    """The metrics of one pair, by its kind (see the module docstring for the frames).
    ``estimator`` / ``threshold_px``: the robust estimator of the model (``a2pm.geometry``;
    threshold None: the estimator's default for E, 3 px for H, 1 px for F)."""
    est = {"estimator": estimator, "threshold_px": threshold_px}
    if pair.kind == "pose":
        out = _pose(pair, matches, s0, s1, est)
        if depth0 is not None:
            out.update(_mma(pair, matches, depth0))
    elif pair.kind == "rectified":
        out = _rectified(pair, matches, s0, s1, est)
    elif pair.kind == "homography":
        out = _homography(pair, matches, s0, s1, image0_size, est)
    else:
        out = _fundamental(pair, matches, s0, s1, est)
    return out


def _median(values: list[float]) -> float | None:
    """Median over pairs (a failed pair counts as infinite); None for no pairs."""
    return float(np.median(values)) if values else None


def _pose_summary(rows: list[dict]) -> dict:
    aucs = pose_auc([r["err_pose"] for r in rows], AUC_THRESHOLDS)
    out = {f"auc{t}": 100.0 * a for t, a in zip(AUC_THRESHOLDS, aucs)}
    out["n_failed"] = sum(bool(r["failed"]) for r in rows)
    return out


def summarize(kind: str, rows: list[dict], has_depth: bool = False) -> dict:
    """Aggregate per-pair rows (each with a ``source``) into the summary of a set;
    area methods' rows (with ``n_areas``) add AOR / AMP@0.6 / ACR over those rows;
    ``area="auto"`` rows (with ``area_used``) add ``areas_share``, the share of pairs on
    which the rule ran the area stage."""
    out = _kind_summary(kind, rows, has_depth)
    area_rows = [r for r in rows if "n_areas" in r]
    if area_rows:
        out.update(area_summary(area_rows))
    if rows and "area_used" in rows[0]:
        out["areas_share"] = float(np.mean([r["area_used"] != "none" for r in rows]))
    return out


def _kind_summary(kind: str, rows: list[dict], has_depth: bool) -> dict:
    if kind in ("pose", "rectified"):
        out = _pose_summary(rows)
        if kind == "rectified":
            out["share_dy_lt1"] = 100.0 * float(np.mean([r["share_dy_lt1"] for r in rows]))
        if has_depth:
            for t in MMA_THRESHOLDS:
                out[f"mma{t}"] = float(np.mean([r[f"mma{t}"] for r in rows]))
        sources = sorted({r["source"] for r in rows})
        if len(sources) > 1:
            out["by_source"] = {}
            for s in sources:
                sub = [r for r in rows if r["source"] == s]
                group = {**_pose_summary(sub), "n_pairs": len(sub)}
                if kind == "rectified":
                    group["share_dy_lt1"] = 100.0 * float(np.mean([r["share_dy_lt1"] for r in sub]))
                out["by_source"][s] = group
        return out
    if kind == "homography":
        transfer = [r["transfer_px"] for r in rows if "transfer_px" in r]
        corner = [r["corner_px"] for r in rows if "corner_px" in r]
        return {"median_transfer_px": _median(transfer),
                "median_corner_px": _median(corner),
                "n_failed": sum(bool(r["failed"]) for r in rows)}
    epi = [r["epi_px"] for r in rows]
    return {"median_epi_px": _median(epi),
            "share_lt1": 100.0 * float(np.mean([e < 1.0 for e in epi])),
            "share_lt2": 100.0 * float(np.mean([e < 2.0 for e in epi])),
            "n_failed": sum(bool(r["failed"]) for r in rows)}


# --- area metrics (SPEC 9): AOR, AMP@0.6, ACR ------------------------------------------------

AMP_THRESHOLD = 0.6   # SPEC 9: AMP@0.6


def box_iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _reprojected_box(pair: Pair, box0, shape1, depth0) -> tuple | None:
    """box0 carried into image 1 by the ground truth, clipped to image 1; None if unknown."""
    h1, w1 = shape1[:2]
    if pair.kind == "homography":
        pts = cv2.perspectiveTransform(box_grid(box0, 8.0)[None], pair.H_0to1)[0]
    elif depth0 is not None:
        grid = box_grid(box0, 4.0)
        pts = project_with_depth(pair, grid, depth0)
        if np.isfinite(pts).all(axis=1).sum() < 0.3 * len(grid):
            return None  # too little depth inside the area to say where it goes
    else:
        return None
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return None
    x0, y0 = np.clip(pts.min(axis=0), 0, [w1, h1])
    x1, y1 = np.clip(pts.max(axis=0), 0, [w1, h1])
    return (float(x0), float(y0), float(x1), float(y1)) if x1 > x0 and y1 > y0 else None


def _coverage(boxes, shape, cells: int = 160) -> float:
    """Share of the image covered by the union of ``boxes`` (on a coarse raster)."""
    h, w = shape[:2]
    mask = np.zeros((cells, cells), bool)
    for b in boxes:
        c0 = int(np.floor(b[0] / w * cells)), int(np.floor(b[1] / h * cells))
        c1 = int(np.ceil(b[2] / w * cells)), int(np.ceil(b[3] / h * cells))
        mask[max(c0[1], 0):min(c1[1], cells), max(c0[0], 0):min(c1[0], cells)] = True
    return float(mask.mean())


def area_metrics(pair: Pair, areas, shape0, shape1, depth0=None, proposals=None,
                 fallback: bool | None = None, truth: AreaTruth | None = None,
                 screened_out=()) -> dict:
    """AOR of each point-matched area pair where the ground truth allows, ACR of the pair
    (percent), and the stage diagnostics: which proposals (``proposals``: every area pair
    the area matcher returned; default ``areas``) and which GAM-kept pairs are right
    (:mod:`a2pm.eval.area_truth`), the matches of each point-matched pair, GAM's status
    counts and whether the whole-image fallback was used.  ``screened_out``: the proposals
    the fusion's support screen dropped (judged as ``raw_right``, with ``right``, over
    everything the area matcher returned)."""
    boxes0 = [a.box0 for a in areas]
    boxes1 = [a.box1 for a in areas]
    out = {"n_areas": len(areas), "n_areas_kept": sum(bool(getattr(a, "kept", True)) for a in areas),
           "acr": 50.0 * (_coverage(boxes0, shape0) + _coverage(boxes1, shape1)) if areas else 0.0}
    if pair.kind == "homography" or depth0 is not None:
        aor = []
        for b0, b1 in zip(boxes0, boxes1):
            projected = _reprojected_box(pair, b0, shape1, depth0)
            if projected is not None:
                aor.append(box_iou(projected, b1))
        out["aor"] = aor
    truth = truth if truth is not None else AreaTruth.load(pair, shape0, shape1, depth0)
    proposals = list(areas if proposals is None else proposals)
    out["n_proposals"] = len(proposals)
    out["right"] = [truth.is_right(a.box0, a.box1) for a in proposals]
    out["raw_right"] = out["right"] + [truth.is_right(a.box0, a.box1) for a in screened_out]
    out["kept_right"] = [truth.is_right(a.box0, a.box1) for a in areas if getattr(a, "kept", False)]
    statuses = [a.status for a in areas if getattr(a, "status", None) is not None]
    out["gam_status"] = {s: statuses.count(s) for s in sorted(set(statuses))}
    out["area_matches"] = [int(a.n_matches) for a in areas
                           if getattr(a, "status", "invalid_box") != "invalid_box"]
    out["fallback"] = bool(fallback) if fallback is not None else out["n_areas_kept"] == 0
    return out


def _share(values: list) -> float | None:
    judged = [v for v in values if v is not None]
    return float(np.mean(judged)) if judged else None


def area_summary(rows: list[dict]) -> dict:
    """Means over a set: AOR and AMP@0.6 over all judged area pairs, ACR over image pairs;
    ``area_precision`` (share of the judged proposals that are right, after the fusion's
    support screen), ``raw_precision`` (the same before it), ``kept_precision``
    (the same over GAM-kept pairs), ``fallback_share`` (share of pairs answered with the
    whole-image matches), ``matches_per_area`` (median over point-matched area pairs) and
    ``gam_status`` (area pairs by GAM status, summed)."""
    out = {"acr": float(np.mean([r["acr"] for r in rows])),
           "areas_per_pair": float(np.mean([r["n_areas"] for r in rows]))}
    aor = [v for r in rows for v in r.get("aor", [])]
    if any("aor" in r for r in rows):
        out["aor"] = 100.0 * float(np.mean(aor)) if aor else 0.0
        out["amp60"] = 100.0 * float(np.mean([v > AMP_THRESHOLD for v in aor])) if aor else 0.0
    if rows and "right" in rows[0]:
        out["proposals_per_pair"] = float(np.mean([r["n_proposals"] for r in rows]))
        out["area_precision"] = _share([v for r in rows for v in r["right"]])
        out["raw_precision"] = _share([v for r in rows for v in r.get("raw_right", r["right"])])
        out["kept_precision"] = _share([v for r in rows for v in r["kept_right"]])
        out["fallback_share"] = float(np.mean([bool(r["fallback"]) for r in rows]))
        per_area = [v for r in rows for v in r["area_matches"]]
        out["matches_per_area"] = float(np.median(per_area)) if per_area else 0.0
        status: dict[str, int] = {}
        for r in rows:
            for k, v in r["gam_status"].items():
                status[k] = status.get(k, 0) + int(v)
        out["gam_status"] = dict(sorted(status.items()))
    return out
