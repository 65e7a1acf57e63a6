"""Metrics against answers known by construction on the real rgbd depth maps."""

import cv2
import numpy as np

from a2pm.eval import load_set
from a2pm.eval.metrics import depth_reprojection_error, pair_metrics, summarize
from a2pm.point_matchers import Matches


def true_matches(pair, depth0, step=37):
    h, w = depth0.shape
    v, u = np.mgrid[5:h - 5:step, 5:w - 5:step].reshape(2, -1)
    z = depth0[v, u] / pair.depth_scale
    keep = z > 0
    u, v, z = u[keep], v[keep], z[keep]
    X0 = np.linalg.inv(pair.K0) @ np.vstack([u * z, v * z, z])
    X1 = pair.T_0to1[:3, :3] @ X0 + pair.T_0to1[:3, 3:4]
    x1 = pair.K1 @ X1
    p1 = (x1[:2] / x1[2]).T
    return Matches(np.column_stack([u, v]).astype(float), p1, np.ones(len(u)))


def test_mma_from_depth_is_exact_for_true_matches_and_drops_with_offset(data_dir):
    pair = load_set(data_dir / "rgbd").pairs[0]
    depth0 = cv2.imread(str(pair.depth0), cv2.IMREAD_UNCHANGED)
    m = true_matches(pair, depth0)
    assert len(m) > 100
    assert np.nanmax(depth_reprojection_error(pair, m, depth0)) < 1e-6
    out = pair_metrics(pair, m, (1.0, 1.0), (1.0, 1.0), (640, 480), depth0)
    assert out["mma3"] == out["mma5"] == out["mma7"] == 100.0
    shifted = Matches(m.points0, m.points1 + np.array([4.0, 0.0]), m.confidence)
    out = pair_metrics(pair, shifted, (1.0, 1.0), (1.0, 1.0), (640, 480), depth0)
    assert out["mma3"] == 0.0 and out["mma5"] == 100.0
    # true matches also give the true pose
    assert out["err_R"] < 0.5


def test_summaries_count_failures_as_infinite():
    rows = [{"source": "a", "err_pose": 1.0, "failed": False},
            {"source": "a", "err_pose": float("inf"), "failed": True}]
    s = summarize("pose", rows)
    assert s["n_failed"] == 1 and s["auc5"] == 45.0  # (0.5 recall over [1,5] + triangle) / 5
    f = summarize("fundamental", [{"epi_px": 0.5, "failed": False}, {"epi_px": 1.5, "failed": False},
                                  {"epi_px": float("inf"), "failed": True}])
    assert f["median_epi_px"] == 1.5
    assert np.isclose(f["share_lt1"], 100 / 3) and np.isclose(f["share_lt2"], 200 / 3)
