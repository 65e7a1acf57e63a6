"""A real pair through the client and the service with real models: DMESA + XFeat, pose
against the ground truth of ../shared/data/rgbd, and the per-image caches reused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from a2pm.geometry import Pose, pose_error_deg
from a2pm_client import Client
from client_helpers import launch_with

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def row(data_dir):
    return json.loads((data_dir / "rgbd" / "pairs.jsonl").read_text().splitlines()[0])


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = launch_with(tmp_path_factory, "dmesa", "xfeat", 480)
    yield s
    s.stop()


def check_pose(result, row):
    assert result.pose.model == "essential" and result.pose.R.shape == (3, 3)
    pose = Pose(result.pose.R, result.pose.t, result.pose.inliers)
    err_R, err_t = pose_error_deg(pose, np.array(row["T_0to1"]))
    assert max(err_R, err_t) < 15.0, (err_R, err_t)
    assert result.pose.n_inliers > 50 and len(result.pose.inliers) == len(result)


def test_dmesa_round_trip_pose_against_ground_truth(server, row, data_dir):
    root = data_dir / "rgbd"
    with Client(server.url) as c:
        info = c.info()
        assert info["versions"].get("segmenter", "").startswith("mobilesam")
        r = c.match(root / row["image0"], root / row["image1"], K0=row["K0"], K1=row["K1"])
        assert r.settings["area"] == "dmesa" and r.settings["matcher"] == "xfeat"
        assert len(r) > 200 and r.areas and r.n_area_pairs >= len(r.areas)
        # every proposal is point-matched, screened out or left over (max_areas), never two
        assert len(r.areas) + len(r.screened_out) <= r.n_area_pairs
        for s in r.screened_out:
            assert s.direction in ("0to1", "1to0") and (s.box0[:2] < s.box0[2:]).all()
        w, h = r.image0.width, r.image0.height
        assert (r.points0 >= -1.0).all() and (r.points0[:, 0] <= w).all() and (r.points0[:, 1] <= h).all()
        for a in r.areas:
            assert 0 <= a.box0[0] < a.box0[2] <= w and 0 <= a.box1[1] < a.box1[3] <= r.image1.height
        assert {"segmentation", "area_matching", "point_matching", "pose", "queue", "total"} <= set(r.timings)
        check_pose(r, row)
        # uploads: the per-image products are computed at upload, matches by id hit the cache
        ref0 = c.upload(root / row["image0"])
        ref1 = c.upload(root / row["image1"])
        # (XFeat's features too: a sparse matcher's per-image product, cached by the match)
        assert ref0.id == r.image0.id and ref0.cache_hits == {"features": True, "segmentation": True}
        again = c.match(ref0, ref1, K0=row["K0"], K1=row["K1"])
        assert again.cache_hits == {"segmentation0": True, "segmentation1": True,
                                "features0": True, "features1": True}
        assert np.array_equal(again.points0, r.points0)  # deterministic, same answer
        check_pose(again, row)


def test_mesa_through_the_client(server, row, data_dir):
    """area="mesa" is an option of the service and the client like dmesa."""
    root = data_dir / "rgbd"
    with Client(server.url) as c:
        assert "mesa" in c.info()["area_methods"]
        r = c.match(root / row["image0"], root / row["image1"], area="mesa", K0=row["K0"], K1=row["K1"])
        assert r.settings["area"] == "mesa" and r.n_area_pairs >= 1 and r.areas
        for a in r.areas:
            assert 0 <= a.box0[0] < a.box0[2] <= r.image0.width
        check_pose(r, row)
        assert "PyMaxflow" in c.info()["versions"]
        # T_Emax = 0: no area match is good enough, the whole-image matches are the answer
        strict = c.match(root / row["image0"], root / row["image1"], area="mesa", mesa_max_energy=0.0)
        assert strict.n_area_pairs == 0 and strict.fallback_used and len(strict) > 200
        assert strict.settings["area_conf"] == {"max_energy": 0.0}


def test_auto_through_the_client(server, row, data_dir):
    """area="auto" and its settings pass through: the answer says what ran and why."""
    root = data_dir / "rgbd"
    with Client(server.url) as c:
        assert "auto" in c.info()["area_methods"]
        forced = c.match(root / row["image0"], root / row["image1"], area="auto",
                         auto_conf={"min_inliers": 100000, "min_inlier_ratio": 0.0,
                                    "min_coverage": 0.0, "max_rotation_deg": 180.0},
                         K0=row["K0"], K1=row["K1"])
        assert forced.settings["area"] == "auto" and forced.area_used == "dmesa"
        assert forced.auto_reason["weak"] == ["n_inliers"] and forced.areas
        assert forced.auto_reason["thresholds"]["min_inliers"] == 100000
        check_pose(forced, row)
        skipped = c.match(root / row["image0"], root / row["image1"], area="auto",
                          auto_conf={"min_inliers": 0, "min_inlier_ratio": 0.0,
                                     "min_coverage": 0.0})
        assert skipped.area_used == "none" and skipped.auto_reason["weak"] == []
        assert skipped.areas == () and "segmentation" not in skipped.timings
        assert skipped.auto_reason["figures"]["n_matches"] == len(skipped)


def test_estimator_through_the_client(server, row, data_dir):
    """options.estimator / estimator_threshold reach the pipeline and come back in settings."""
    root = data_dir / "rgbd"
    with Client(server.url) as c:
        assert c.info()["defaults"]["estimator"] == "opencv"
        r = c.match(root / row["image0"], root / row["image1"], area="none", K0=row["K0"],
                    K1=row["K1"], estimator="poselib", estimator_threshold=1.5)
        assert r.settings["estimator"] == "poselib" and r.settings["estimator_threshold"] == 1.5
        check_pose(r, row)
