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
from .datasets import Pair

__all__ = ["pair_metrics", "summarize", "MMA_THRESHOLDS", "AUC_THRESHOLDS"]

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


def _pose(pair: Pair, matches: Matches, s0, s1) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    pose = estimate_pose(p0, p1, scale_intrinsics(pair.K0, s0), scale_intrinsics(pair.K1, s1))
    err_R, err_t = pose_error_deg(pose, pair.T_0to1)
    return {"err_R": err_R, "err_t": err_t, "err_pose": max(err_R, err_t),
            "n_inliers": 0 if pose is None else pose.n_inliers, "failed": pose is None}


def _rectified(pair: Pair, matches: Matches, s0, s1) -> dict:
    out = _pose(pair, matches, s0, s1)
    dy = np.abs(matches.points0[:, 1] - matches.points1[:, 1])
    out["share_dy_lt1"] = float(np.mean(dy < 1.0)) if len(dy) else 0.0
    return out


def _homography(pair: Pair, matches: Matches, s0, s1, image0_size) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    H, _ = estimate_homography(p0, p1, H_THRESHOLD_PX)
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


def _fundamental(pair: Pair, matches: Matches, s0, s1) -> dict:
    p0, p1 = _resized(matches, s0, s1)
    F, _ = estimate_fundamental(p0, p1, F_THRESHOLD_PX)
    if F is None:
        return {"epi_px": math.inf, "failed": True}
    F = _resize_matrix(s1).T @ F @ _resize_matrix(s0)
    d = symmetric_epipolar_distance(F, pair.points0, pair.points1)
    return {"epi_px": float(np.median(d)), "failed": False}


def depth_reprojection_error(pair: Pair, matches: Matches, depth0: np.ndarray) -> np.ndarray:
    """Pixel error of each match under depth0 and the true pose; NaN where depth is missing."""
    p0 = matches.points0
    h, w = depth0.shape
    u = np.clip(np.round(p0[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(p0[:, 1]).astype(int), 0, h - 1)
    z = depth0[v, u].astype(np.float64) / pair.depth_scale
    X0 = np.linalg.inv(pair.K0) @ np.vstack([p0[:, 0] * z, p0[:, 1] * z, z])
    X1 = pair.T_0to1[:3, :3] @ X0 + pair.T_0to1[:3, 3:4]
    x1 = pair.K1 @ X1
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (x1[:2] / x1[2]).T
        err = np.linalg.norm(proj - matches.points1, axis=1)
    err[(z <= 0) | (X1[2] <= 0)] = np.nan
    return err


def _mma(pair: Pair, matches: Matches, depth0: np.ndarray) -> dict:
    err = depth_reprojection_error(pair, matches, depth0)
    valid = err[np.isfinite(err)]
    return {f"mma{t}": (float(np.mean(valid < t)) * 100.0 if len(valid) else 0.0)
            for t in MMA_THRESHOLDS}


def pair_metrics(pair: Pair, matches: Matches, s0, s1, image0_size, depth0=None) -> dict:
    """The metrics of one pair, by its kind (see the module docstring for the frames)."""
    if pair.kind == "pose":
        out = _pose(pair, matches, s0, s1)
        if depth0 is not None:
            out.update(_mma(pair, matches, depth0))
    elif pair.kind == "rectified":
        out = _rectified(pair, matches, s0, s1)
    elif pair.kind == "homography":
        out = _homography(pair, matches, s0, s1, image0_size)
    else:
        out = _fundamental(pair, matches, s0, s1)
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
    """Aggregate per-pair rows (each with a ``source``) into the summary of a set."""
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
