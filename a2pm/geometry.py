"""Two-view geometry: relative pose, fundamental matrix, homography, errors, AUC.

Robust estimation, by ``estimator``: ``"opencv"`` (MAGSAC++, OpenCV ``USAC_MAGSAC``; SPEC 7,
the default) or ``"poselib"`` (PoseLib's LO-RANSAC with non-linear refinement, BSD-3);
each with its own default threshold (:data:`DEFAULT_THRESHOLDS`).  Conventions: points
are ``N x 2`` pixel arrays; a pose (R, t) maps camera-0 coordinates to camera 1,
``X1 = R X0 + t`` with ``|t| = 1``, exactly what ``cv2.recoverPose`` estimates.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError, InputError
from .image_io import longer_side_scale

logger = logging.getLogger(__name__)

__all__ = [
    "Pose", "check_intrinsics", "estimate_pose", "estimate_fundamental", "estimate_homography",
    "sampson_distance", "symmetric_epipolar_distance", "fundamental_from_pose",
    "rotation_error_deg", "translation_error_deg", "pose_error_deg", "pose_auc",
    "scale_intrinsics", "scale_points", "pose_at_size", "ESTIMATORS", "DEFAULT_THRESHOLDS",
    "check_estimator",
]

# SPEC.md section 7: MAGSAC++, 0.5 px / mean focal length, confidence 0.99999, 10000 iterations
POSE_THRESHOLD_PX = 0.5
POSE_CONFIDENCE = 0.99999
POSE_MAX_ITERS = 10000
MIN_MATCHES = 5

#: the robust estimators, and each one's default inlier threshold in pixels per model
ESTIMATORS = ("opencv", "poselib")
DEFAULT_THRESHOLDS = {
    # SPEC 7: MAGSAC++ at 0.5 px for E; SPEC 6: 1 px for F; 3 px, the usual H benchmark setting
    "opencv": {"essential": POSE_THRESHOLD_PX, "fundamental": 1.0, "homography": 3.0},
    # choice: LO-RANSAC scores inliers with a hard threshold, so it wants a wider one than
    # MAGSAC++'s marginalised 0.5 px (issue 11: xfeat_lighterglue@640 AUC@10 at 1 px, temple
    # 58.7 -> 67.1, rgbd 79.6 -> 83.2, kitti00 72.2 -> 73.6 over MAGSAC++ at 0.5 px)
    "poselib": {"essential": 1.0, "fundamental": 1.0, "homography": 3.0},
}


def check_estimator(estimator: str, threshold_px: float | None = None,
                    field: str = "estimator") -> None:
    """A ConfigError naming the field unless ``estimator`` is known and the threshold positive."""
    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {estimator!r}; allowed: {', '.join(ESTIMATORS)}",
                          field=field)
    if threshold_px is not None and (isinstance(threshold_px, bool) or
                                     not isinstance(threshold_px, (int, float)) or
                                     not np.isfinite(threshold_px) or not 0 < threshold_px <= 100):
        raise ConfigError(f"estimator_threshold must be a number of pixels in (0, 100], got "
                          f"{threshold_px!r}", field="estimator_threshold")


def _threshold(estimator: str, model: str, threshold_px: float | None) -> float:
    check_estimator(estimator, threshold_px)
    return DEFAULT_THRESHOLDS[estimator][model] if threshold_px is None else float(threshold_px)


def _poselib():
    try:
        import poselib
    except ImportError:  # pragma: no cover - in the lock; a user may uninstall it
        raise ConfigError("estimator 'poselib' needs the poselib package (pip install poselib)",
                          field="estimator") from None
    return poselib


def _poselib_ransac(threshold_key: str, threshold: float, confidence: float, max_iters: int) -> dict:
    return {threshold_key: float(threshold), "success_prob": float(confidence),
            "max_iterations": int(max_iters), "min_iterations": min(1000, int(max_iters))}


def _poselib_camera(K: np.ndarray) -> dict:
    # PINHOLE: fx, fy, cx, cy; the size only bounds nothing in relative pose, taken from K
    return {"model": "PINHOLE", "width": int(round(2 * K[0, 2] + 1)),
            "height": int(round(2 * K[1, 2] + 1)),
            "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}


@dataclass(frozen=True)
class Pose:
    """A relative pose: ``X1 = R X0 + t``; ``inliers`` is a boolean mask over the matches."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _points(p, field: str) -> np.ndarray:
    arr = np.asarray(p, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{field} must be an N x 2 array, got shape {arr.shape}", field=field)
    if not np.isfinite(arr).all():
        raise InputError(f"{field} holds non-finite coordinates", field=field)
    return arr


def check_intrinsics(K, field: str = "K") -> np.ndarray:
    """Validate a 3x3 camera matrix: finite, invertible, positive focal lengths."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{field} must be a 3x3 matrix of numbers", field=field) from None
    if K.shape != (3, 3):
        raise InputError(f"{field} must be a 3x3 matrix, got shape {K.shape}", field=field)
    if not np.isfinite(K).all():
        raise InputError(f"{field} holds non-finite values", field=field)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(np.linalg.det(K)) < 1e-12:
        raise InputError(f"{field} is singular or has a non-positive focal length", field=field)
    return K


def scale_intrinsics(K: np.ndarray, scale) -> np.ndarray:
    """K for the image resized by ``scale = (sx, sy)`` (pixel centres kept consistent)."""
    sx, sy = scale
    S = np.diag([sx, sy, 1.0])
    # pixel-centre convention: u' + 0.5 = (u + 0.5) * s
    S[0, 2], S[1, 2] = 0.5 * sx - 0.5, 0.5 * sy - 0.5
    return S @ np.asarray(K, dtype=np.float64)


def scale_points(points, scale) -> np.ndarray:
    """Pixel coordinates in the image resized by ``scale = (sx, sy)`` (the pixel-centre
    convention of :func:`scale_intrinsics`)."""
    return (np.asarray(points, dtype=np.float64) + 0.5) * np.asarray(scale) - 0.5


def pose_at_size(points0, points1, shape0, shape1, K0, K1, size: int,
                 estimator: str = "opencv", threshold_px: float | None = None) -> "Pose | None":
    """The pose protocol: matches (pixels of the images of ``shape0`` / ``shape1``) and K
    brought to the frame whose longer side is ``size``, so that the estimator's threshold is
    in pixels of the point matcher's resolution."""
    s0, s1 = longer_side_scale(shape0, size), longer_side_scale(shape1, size)
    return estimate_pose(scale_points(points0, s0), scale_points(points1, s1),
                         scale_intrinsics(K0, s0), scale_intrinsics(K1, s1), threshold_px,
                         estimator=estimator)


def _robust(estimate, what: str, fallback: int = cv2.RANSAC):
    """``estimate(cv2.USAC_MAGSAC)``; where OpenCV's USAC asserts instead of answering (it
    does on some near-degenerate real match sets, e.g. a planar area of rectified stereo:
    ``!model.empty()`` in ``setModelParameters``), classic RANSAC with the same settings;
    ``(None, None)`` if that fails too."""
    try:
        return estimate(cv2.USAC_MAGSAC)
    except cv2.error as exc:
        logger.warning("MAGSAC++ failed on this %s (%s); falling back to RANSAC", what,
                       str(exc).strip().splitlines()[-1][:120])
    try:
        return estimate(fallback)
    except cv2.error:
        return None, None


def estimate_pose(points0, points1, K0, K1, threshold_px: float | None = None,
                  confidence: float = POSE_CONFIDENCE, max_iters: int = POSE_MAX_ITERS,
                  estimator: str = "opencv") -> Pose | None:
    """Relative pose from matches: with ``"opencv"`` the essential matrix with MAGSAC++ then
    ``recoverPose``; with ``"poselib"`` LO-RANSAC on the 5-point solver with refinement.
    ``threshold_px`` None: the estimator's default (:data:`DEFAULT_THRESHOLDS`).

    Returns None when there are too few matches or no model is found.
    """
    threshold_px = _threshold(estimator, "essential", threshold_px)
    p0, p1 = _points(points0, "points0"), _points(points1, "points1")
    K0, K1 = check_intrinsics(K0, "K0"), check_intrinsics(K1, "K1")
    if len(p0) != len(p1):
        raise InputError("points0 and points1 must have the same length", field="points1")
    if len(p0) < MIN_MATCHES:
        return None
    if estimator == "poselib":
        pose, info = _poselib().estimate_relative_pose(
            p0, p1, _poselib_camera(K0), _poselib_camera(K1),
            _poselib_ransac("max_epipolar_error", threshold_px, confidence, max_iters), {})
        inliers = np.asarray(info.get("inliers", []), dtype=bool)
        t = np.asarray(pose.t, dtype=np.float64)
        if info.get("num_inliers", 0) < MIN_MATCHES or len(inliers) != len(p0) or \
                not np.linalg.norm(t) > 0:
            return None
        return Pose(R=np.asarray(pose.R, dtype=np.float64), t=t / np.linalg.norm(t),
                    inliers=inliers)
    n0 = (p0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    n1 = (p1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    thr = threshold_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    E, mask = _robust(lambda method: cv2.findEssentialMat(
        n0, n1, np.eye(3), method=method, prob=confidence, threshold=thr, maxIters=max_iters),
        "essential matrix")
    if E is None or mask is None:
        return None
    best = None
    for k in range(len(E) // 3):  # some estimators return several stacked solutions
        n, R, t, pose_mask = cv2.recoverPose(E[3 * k:3 * k + 3], n0, n1, np.eye(3), 1e9,
                                             mask=mask.copy())[:4]
        if best is None or n > best[0]:
            best = (n, R, t.ravel(), pose_mask.ravel() > 0)
    if best is None or best[0] == 0:
        return None
    return Pose(R=best[1], t=best[2] / np.linalg.norm(best[2]), inliers=best[3])


def _poselib_model(fn, p0, p1, key: str, threshold: float, confidence: float, max_iters: int,
                   minimum: int):
    M, info = fn(p0, p1, _poselib_ransac(key, threshold, confidence, max_iters), {})
    inliers = np.asarray(info.get("inliers", []), dtype=bool)
    if info.get("num_inliers", 0) < minimum or len(inliers) != len(p0):
        return None, None
    return np.asarray(M, dtype=np.float64), inliers


def estimate_fundamental(points0, points1, threshold_px: float | None = 1.0,
                         confidence: float = 0.99999, max_iters: int = 10000,
                         estimator: str = "opencv"):
    """Fundamental matrix with MAGSAC++ (``"opencv"``) or LO-RANSAC (``"poselib"``);
    returns (F, inlier mask) or (None, None)."""
    threshold_px = _threshold(estimator, "fundamental", threshold_px)
    p0, p1 = _points(points0, "points0"), _points(points1, "points1")
    if len(p0) < 8:
        return None, None
    if estimator == "poselib":
        return _poselib_model(_poselib().estimate_fundamental, p0, p1, "max_epipolar_error",
                              threshold_px, confidence, max_iters, 8)
    F, mask = _robust(lambda method: cv2.findFundamentalMat(p0, p1, method, threshold_px,
                                                            confidence, max_iters),
                      "fundamental matrix", fallback=cv2.FM_RANSAC)
    if F is None or F.shape != (3, 3) or mask is None:
        return None, None
    return F, mask.ravel() > 0


def estimate_homography(points0, points1, threshold_px: float | None = 3.0,
                        confidence: float = 0.99999, max_iters: int = 10000,
                        estimator: str = "opencv"):
    """Homography ``x1 ~ H x0`` with MAGSAC++ (``"opencv"``) or LO-RANSAC (``"poselib"``);
    returns (H, inlier mask) or (None, None)."""
    threshold_px = _threshold(estimator, "homography", threshold_px)
    p0, p1 = _points(points0, "points0"), _points(points1, "points1")
    if len(p0) < 4:
        return None, None
    if estimator == "poselib":
        return _poselib_model(_poselib().estimate_homography, p0, p1, "max_reproj_error",
                              threshold_px, confidence, max_iters, 4)
    H, mask = _robust(lambda method: cv2.findHomography(p0, p1, method, threshold_px,
                                                        maxIters=max_iters, confidence=confidence),
                      "homography")
    if H is None or mask is None:
        return None, None
    return H, mask.ravel() > 0


def _homogeneous(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, np.ones((len(p), 1))], axis=1)


def sampson_distance(F, points0, points1) -> np.ndarray:
    """First-order geometric (Sampson) distance of each match to ``F``, in pixels."""
    x0, x1 = _homogeneous(np.asarray(points0, float)), _homogeneous(np.asarray(points1, float))
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def symmetric_epipolar_distance(F, points0, points1) -> np.ndarray:
    """Mean of the two point-to-epipolar-line distances (pixels) of each match."""
    x0, x1 = _homogeneous(np.asarray(points0, float)), _homogeneous(np.asarray(points1, float))
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    r = np.abs(np.sum(x1 * Fx0, axis=1))
    d1 = r / np.maximum(np.hypot(Fx0[:, 0], Fx0[:, 1]), 1e-300)
    d0 = r / np.maximum(np.hypot(Ftx1[:, 0], Ftx1[:, 1]), 1e-300)
    return 0.5 * (d0 + d1)


def _skew(v) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def fundamental_from_pose(R, t, K0, K1) -> np.ndarray:
    """F with ``x1^T F x0 = 0`` for the pose ``X1 = R X0 + t``."""
    E = _skew(np.asarray(t, float).ravel()) @ np.asarray(R, float)
    return np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)


def rotation_error_deg(R_est, R_gt) -> float:
    """The angle of ``R_est^T R_gt`` in degrees, as atan2(sin, cos) from its antisymmetric
    part and its trace: arccos of the trace alone is ill-conditioned near 0, and a truth
    written with 6 decimals is orthonormal to ~1e-6 only, which moved arccos's small angles
    by up to ~0.05 deg (measured on Strecha's cameras: 0.000 instead of 0.042 deg)."""
    M = np.asarray(R_est, dtype=np.float64).T @ np.asarray(R_gt, dtype=np.float64)
    sin = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    cos = (np.trace(M) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sin, cos)))


def translation_error_deg(t_est, t_gt) -> float:
    """Angle between translation directions, as min(a, 180 - a) (the sign is unobservable)."""
    a, b = np.asarray(t_est, float).ravel(), np.asarray(t_gt, float).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return float("inf")
    ang = float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))
    return min(ang, 180.0 - ang)


def pose_error_deg(pose: Pose | None, T_0to1) -> tuple[float, float]:
    """(rotation error, translation direction error) in degrees; inf for a failed estimate."""
    if pose is None:
        return float("inf"), float("inf")
    T = np.asarray(T_0to1, dtype=np.float64)
    return rotation_error_deg(pose.R, T[:3, :3]), translation_error_deg(pose.t, T[:3, 3])


def pose_auc(errors, thresholds=(5, 10, 20)) -> list[float]:
    """Area under the cumulative pose-error curve up to each threshold (SuperGlue), in [0, 1]."""
    errors = np.sort(np.asarray(list(errors), dtype=np.float64))
    if len(errors) == 0:
        return [0.0 for _ in thresholds]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [t]])
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs
