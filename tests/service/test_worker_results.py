"""What a worker sends back, checked in-process (cheap settings; the live tests cover the rest)."""

from __future__ import annotations

import numpy as np

from a2pm.cache import Cache
from a2pm.pipeline import Pipeline
from service.worker import _run_match, warmup_images


def test_match_result_of_a_worker(tmp_path):
    a, b = warmup_images()
    assert a.shape == b.shape == (240, 320, 3)
    pipeline = Pipeline(cache=Cache(tmp_path / "cache"))
    opts = {"area": "none", "matcher": "sift", "size": 320}
    out = _run_match(pipeline, {"image0": a, "image1": b, "options": opts})
    n = len(out["points0"])
    assert n > 50 and out["points1"].shape == (n, 2) and out["confidence"].shape == (n,)
    shift = np.median(out["points0"][:, 0] - out["points1"][:, 0])
    assert abs(shift - 6.0) < 0.5  # image 1 is image 0 moved 6 px to the left
    pose = out["pose"]
    assert pose["model"] == "fundamental" and pose["F"].shape == (3, 3) and pose["R"] is None
    assert pose["inlier_mask"].dtype == bool and pose["inlier_mask"].sum() > 0.5 * n
    K = [[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]
    out = _run_match(pipeline, {"image0": a, "image1": b, "options": {**opts, "K0": K, "K1": K}})
    assert out["pose"]["model"] == "essential" and out["pose"]["R"].shape == (3, 3)
    assert out["versions"]["a2pm"] and out["settings"]["matcher"] == "sift"
    assert out["area_used"] == "none" and out["auto_reason"] is None
    assert out["screened_out"] == [] and out["n_area_pairs"] == 0  # no area stage ran
    out = _run_match(pipeline, {"image0": a, "image1": b, "options": {**opts, "area": "auto"}})
    assert out["area_used"] == "none" and out["auto_reason"]["figures"]["n_matches"] == n


def test_fusion_options_reach_the_pipeline_as_its_fusion_conf():
    from service.schemas import MatchOptions
    defaults = {"area": "dmesa", "matcher": "xfeat_lighterglue", "size": 640}
    got = MatchOptions(crop_keypoints=512, max_areas=3).for_worker(defaults)
    assert got["fusion_conf"] == {"crop_keypoints": 512, "max_areas": 3}
    assert MatchOptions().for_worker(defaults)["fusion_conf"] is None  # the fusion's defaults
