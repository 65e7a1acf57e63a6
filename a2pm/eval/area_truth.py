"""Is an area pair right?  Judged against the ground truth of its image pair.

An area pair ``(box0, box1)`` is *right* when its two boxes show the same part of the
scene.  Both directions are measured on a grid of points over each box (every
``GRID_PX`` pixels of the original image):

- ``cover01``: the share of box0's grid points whose true correspondence can lie in box1;
- ``cover10``: the same from box1 into box0;
- right when ``min(cover01, cover10) >= RIGHT_SHARE``.

"Can lie in box1", by the ground truth the pair has:

- **depth** (``rgbd``, ``indoor``): the point is carried into the other image by its own
  depth map and the true pose (box0 with depth0 and T_0to1, box1 with depth1 and its
  inverse) and must land inside the other box; a point landing outside the other image,
  or behind its camera, counts as not covered; points without depth are not judged
  (fewer than 30 % judged: the pair is not judged);
- **homography**: the point mapped by H (box1's by H^-1) must land inside the other box;
- **epipolar** (pose sets without depth, rectified stereo; fundamental sets through F
  fitted to their manual correspondences): the point's true epipolar line must cross
  the other box.  Without depth a point's partner is known only up to its line, so
  this is a necessary condition: a wrong pair whose other box lies on the same epipolar
  band passes (rectified stereo: any two boxes sharing rows).  It still catches the
  failures that matter: a box matched to the other half of the scene, or out of view.

``RIGHT_SHARE`` = 0.5 **(choice)**: most of each box must be able to show the other;
AOR (the IoU of the reprojected box0 with box1, SPEC 9) stays as the stricter figure
beside it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..geometry import fundamental_from_pose
from .datasets import Pair

__all__ = ["GRID_PX", "RIGHT_SHARE", "AreaTruth", "box_grid"]

GRID_PX = 8.0         # choice: an 8 px grid (a 200x200 box has 625 points)
RIGHT_SHARE = 0.5     # choice: see the module docstring
MIN_JUDGED = 0.3      # as the AOR's reprojection: under 30 % of the points with depth, no verdict


def box_grid(box, step: float = GRID_PX) -> np.ndarray:
    """Points every ``step`` px over ``box`` (x0, y0, x1, y1), cell centres, ``N x 2``."""
    xs = np.arange(box[0] + 0.5 * step, box[2], step)
    ys = np.arange(box[1] + 0.5 * step, box[3], step)
    if len(xs) == 0:
        xs = np.array([(box[0] + box[2]) / 2.0])
    if len(ys) == 0:
        ys = np.array([(box[1] + box[3]) / 2.0])
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def _inside(points: np.ndarray, box) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    return (x >= box[0]) & (x < box[2]) & (y >= box[1]) & (y < box[3])


def _project_depth(points: np.ndarray, depth: np.ndarray, depth_scale: float, K_src, K_dst,
                   T: np.ndarray, shape_dst) -> tuple[np.ndarray, np.ndarray]:
    """(projected points, judged mask): points carried by their depth and pose ``T``;
    projections outside the destination image or behind its camera become NaN."""
    h, w = depth.shape
    u = np.clip(np.round(points[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(points[:, 1]).astype(int), 0, h - 1)
    z = depth[v, u].astype(np.float64) / depth_scale
    judged = z > 0
    X = np.linalg.inv(K_src) @ np.vstack([points[:, 0] * z, points[:, 1] * z, z])
    X = T[:3, :3] @ X + T[:3, 3:4]
    x = K_dst @ X
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = (x[:2] / x[2]).T
    hd, wd = shape_dst[:2]
    off = (X[2] <= 0) | ~np.isfinite(proj).all(axis=1) | (proj[:, 0] < -0.5) | \
        (proj[:, 0] > wd - 0.5) | (proj[:, 1] < -0.5) | (proj[:, 1] > hd - 0.5)
    proj[off] = np.nan
    return proj, judged


def _lines_cross(F: np.ndarray, points: np.ndarray, box) -> np.ndarray:
    """Whether the epipolar line ``F x`` of each point crosses ``box`` in the other image."""
    x = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    lines = x @ F.T                                      # a x + b y + c = 0
    corners = np.array([[box[0], box[1], 1.0], [box[2], box[1], 1.0],
                        [box[0], box[3], 1.0], [box[2], box[3], 1.0]])
    side = lines @ corners.T                             # N x 4
    return (side.min(axis=1) <= 0) & (side.max(axis=1) >= 0)


class AreaTruth:
    """The ground truth of one pair, ready to judge any number of its area pairs.

    ``method``: ``"depth"`` (with the epipolar test where depth is missing),
    ``"homography"``, ``"epipolar"``, or None when the pair carries nothing to judge by.
    """

    def __init__(self, pair: Pair, shape0, shape1, depth0: np.ndarray | None = None,
                 depth1: np.ndarray | None = None):
        self.pair, self.shape0, self.shape1 = pair, shape0[:2], shape1[:2]
        self.depth0, self.depth1 = depth0, depth1
        self.F = None
        if pair.kind == "homography" and pair.H_0to1 is not None:
            self.method = "homography"
        elif pair.T_0to1 is not None and pair.K0 is not None:
            with_depth = depth0 is not None and depth1 is not None
            self.method = "depth" if with_depth else "epipolar"
            T = np.asarray(pair.T_0to1, dtype=np.float64)
            self.F = fundamental_from_pose(T[:3, :3], T[:3, 3], pair.K0, pair.K1)
        elif pair.points0 is not None and len(pair.points0) >= 8:
            F, _ = cv2.findFundamentalMat(np.asarray(pair.points0, np.float64),
                                          np.asarray(pair.points1, np.float64), cv2.FM_LMEDS)
            self.method = "epipolar" if F is not None and F.shape == (3, 3) else None
            self.F = F if self.method else None
        else:
            self.method = None

    @classmethod
    def load(cls, pair: Pair, shape0, shape1, depth0: np.ndarray | None = None) -> "AreaTruth":
        """As the constructor, reading depth1 from the pair's manifest when it names one."""
        depth1 = None
        if depth0 is not None and pair.depth1 is not None:
            depth1 = cv2.imread(str(Path(pair.depth1)), cv2.IMREAD_UNCHANGED)
            depth1 = depth1 if depth1 is not None and depth1.ndim == 2 else None
        return cls(pair, shape0, shape1, depth0, depth1)

    def _cover(self, box_src, box_dst, forward: bool) -> float | None:
        pts = box_grid(box_src)
        if self.method == "homography":
            H = np.asarray(self.pair.H_0to1, dtype=np.float64)
            H = H if forward else np.linalg.inv(H)
            return float(_inside(cv2.perspectiveTransform(pts[None], H)[0], box_dst).mean())
        if self.method == "epipolar":
            return float(_lines_cross(self.F if forward else self.F.T, pts, box_dst).mean())
        pair = self.pair
        T = np.asarray(pair.T_0to1, dtype=np.float64)
        if forward:
            proj, judged = _project_depth(pts, self.depth0, pair.depth_scale, pair.K0, pair.K1, T,
                                          self.shape1)
        else:
            proj, judged = _project_depth(pts, self.depth1, pair.depth_scale, pair.K1, pair.K0,
                                          np.linalg.inv(T), self.shape0)
        if judged.mean() < MIN_JUDGED:   # too little depth: the epipolar test instead
            return float(_lines_cross(self.F if forward else self.F.T, pts, box_dst).mean())
        ok = np.isfinite(proj).all(axis=1)
        landed = np.zeros(len(pts), bool)
        landed[ok] = _inside(proj[ok], box_dst)
        return float(landed[judged].mean())

    def coverage(self, box0, box1) -> tuple[float, float] | None:
        """``(cover01, cover10)``, or None when the pair cannot be judged."""
        if self.method is None:
            return None
        c01, c10 = self._cover(box0, box1, True), self._cover(box1, box0, False)
        return None if c01 is None or c10 is None else (c01, c10)

    def is_right(self, box0, box1) -> bool | None:
        """Whether the area pair shows the same part of the scene (None: cannot say)."""
        cov = self.coverage(box0, box1)
        return None if cov is None else bool(min(cov) >= RIGHT_SHARE)
