"""Area pairs judged right or wrong against the ground truth (a2pm.eval.area_truth), and the
stage diagnostics of the evaluation summary."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from a2pm.eval import load_set
from a2pm.eval.area_truth import AreaTruth
from a2pm.eval.datasets import Pair
from a2pm.eval.metrics import area_metrics, summarize
from a2pm.fusion.gam import AreaRecord

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
W, H = 640, 480


def sideways_pose(tx=0.3):
    """Camera 1 moved right by ``tx`` (m) and turned 5 deg: epipolar lines nearly horizontal."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(5), 0.0]))[0]
    T[:3, 3] = [-tx, 0.0, 0.0]
    return T


def project(T, points0, depth):
    X0 = np.linalg.inv(K) @ np.vstack([points0[:, 0] * depth, points0[:, 1] * depth,
                                       np.full(len(points0), depth)])
    x1 = K @ (T[:3, :3] @ X0 + T[:3, 3:4])
    return (x1[:2] / x1[2]).T


def pose_pair(T, **extra):
    return Pair(id="synthetic", kind="pose", image0=Path("a.png"), image1=Path("b.png"),
                K0=K, K1=K, T_0to1=T, **extra)


def true_box1(T, box0, depth):
    corners = np.array([[box0[0], box0[1]], [box0[2], box0[1]], [box0[0], box0[3]],
                        [box0[2], box0[3]]], dtype=float)
    p = project(T, corners, depth)
    return (*p.min(axis=0), *p.max(axis=0))


def test_epipolar_test_on_a_hand_built_pose_tells_a_right_pair_from_a_wrong_one():
    T = sideways_pose()
    truth = AreaTruth(pose_pair(T), (H, W), (H, W))
    assert truth.method == "epipolar"
    box0 = (200.0, 60.0, 360.0, 200.0)                    # the upper part of the view
    right = true_box1(T, box0, depth=3.0)
    assert truth.is_right(box0, right) is True
    c01, c10 = truth.coverage(box0, right)
    assert c01 > 0.95 and c10 > 0.95
    wrong = (200.0, 300.0, 360.0, 440.0)                  # the lower part: no epipolar line meets it
    assert truth.is_right(box0, wrong) is False
    assert max(truth.coverage(box0, wrong)) < 0.1
    # half overlapping in rows: about half of box0's lines cross it, under the 0.5 bar both ways
    half = (right[0], right[1] + 0.6 * (right[3] - right[1]), right[2], right[3] + 150)
    assert truth.is_right(box0, half) is False


def test_depth_test_is_exact_where_the_epipolar_test_can_only_say_maybe():
    T = sideways_pose()
    depth = np.full((H, W), 3000, np.uint16)              # a wall 3 m away, depth_scale 1000
    pair = pose_pair(T, depth0=Path("d0.png"), depth1=Path("d1.png"), depth_scale=1000.0)
    truth = AreaTruth(pair, (H, W), (H, W), depth, depth)
    assert truth.method == "depth"
    box0 = (200.0, 60.0, 360.0, 200.0)
    right = true_box1(T, box0, depth=3.0)
    assert truth.is_right(box0, right) is True
    # the same rows, 250 px to the left: the epipolar lines cross it, the depth says no
    shifted = (right[0] - 250, right[1], right[2] - 250, right[3])
    assert AreaTruth(pose_pair(T), (H, W), (H, W)).is_right(box0, shifted) is True
    assert truth.is_right(box0, shifted) is False
    # no depth inside the boxes: the epipolar test decides
    empty = np.zeros((H, W), np.uint16)
    assert AreaTruth(pair, (H, W), (H, W), empty, empty).is_right(box0, shifted) is True
    assert AreaTruth(pair, (H, W), (H, W), empty, empty).is_right(box0, (200.0, 300.0, 360.0,
                                                                          440.0)) is False


def test_homography_test_maps_both_ways():
    Hm = np.array([[1.0, 0.05, 30.0], [0.0, 1.1, -10.0], [0.0, 0.0, 1.0]])
    pair = Pair(id="h", kind="homography", image0=Path("a.png"), image1=Path("b.png"), H_0to1=Hm)
    truth = AreaTruth(pair, (H, W), (H, W))
    box0 = (100.0, 100.0, 300.0, 260.0)
    c = cv2.perspectiveTransform(np.array([[[100, 100], [300, 100], [100, 260], [300, 260]]],
                                          dtype=np.float64), Hm)[0]
    assert truth.is_right(box0, (*c.min(axis=0), *c.max(axis=0))) is True
    assert truth.is_right(box0, (400.0, 300.0, 600.0, 460.0)) is False


def test_real_indoor_pair_with_both_depth_maps(data_dir):
    pair = load_set(data_dir / "indoor").pairs[0]
    depth0 = cv2.imread(str(pair.depth0), cv2.IMREAD_UNCHANGED)
    image = cv2.imread(str(pair.image0))
    truth = AreaTruth.load(pair, image.shape, cv2.imread(str(pair.image1)).shape, depth0)
    assert truth.method == "depth" and truth.depth1 is not None
    h, w = depth0.shape
    box0 = (w * 0.4, h * 0.35, w * 0.6, h * 0.65)
    # box1 from the depth reprojection of box0's grid: right; the mirrored box: not
    from a2pm.eval.area_truth import _project_depth, box_grid
    proj, _ = _project_depth(box_grid(box0), depth0, pair.depth_scale, pair.K0, pair.K1,
                             pair.T_0to1, image.shape)
    proj = proj[np.isfinite(proj).all(axis=1)]
    assert len(proj) > 50
    box1 = (*np.percentile(proj, 2, axis=0), *np.percentile(proj, 98, axis=0))
    assert truth.is_right(box0, box1) is True
    # a box of the same size in each corner of image 1 that misses box1: never right
    bw, bh = box1[2] - box1[0], box1[3] - box1[1]
    corners = [(0.0, 0.0), (w - bw, 0.0), (0.0, h - bh), (w - bw, h - bh)]
    far = [(x, y, x + bw, y + bh) for x, y in corners
           if x + bw <= box1[0] or x >= box1[2] or y + bh <= box1[1] or y >= box1[3]]
    verdicts = [truth.is_right(box0, b) for b in far]
    assert False in verdicts and True not in verdicts


def record(box0, box1, status, n):
    return AreaRecord(box0=box0, box1=box1, n_matches=n, n_inliers=n, kept=status == "kept",
                      mean_sampson=None, consistency=None, status=status)


def test_summary_keys_are_present_and_in_range():
    T = sideways_pose()
    pair = pose_pair(T)
    box0 = (200.0, 60.0, 360.0, 200.0)
    right, wrong = true_box1(T, box0, 3.0), (200.0, 300.0, 360.0, 440.0)
    rows = []
    for areas, fallback in (([record(box0, right, "kept", 150), record(box0, wrong, "inconsistent", 40)],
                             False),
                            ([record(box0, wrong, "few_matches", 12)], True),
                            ([], True)):
        row = {"source": "s", "err_pose": 3.0, "failed": False}
        row.update(area_metrics(pair, areas, (H, W), (H, W), fallback=fallback))
        rows.append(row)
    s = summarize("pose", rows)
    assert s["area_precision"] == pytest.approx(1 / 3)          # 1 right of 3 judged proposals
    assert s["kept_precision"] == 1.0
    assert s["fallback_share"] == pytest.approx(2 / 3)
    assert s["matches_per_area"] == 40.0                        # median of 150, 40, 12
    assert s["gam_status"] == {"few_matches": 1, "inconsistent": 1, "kept": 1}
    for key in ("area_precision", "kept_precision", "fallback_share"):
        assert 0.0 <= s[key] <= 1.0
    assert rows[0]["right"] == [True, False] and rows[0]["kept_right"] == [True]
