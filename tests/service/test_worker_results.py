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
    shared = MatchOptions(crop_features="shared").for_worker(defaults)
    assert shared["fusion_conf"] == {"crop_features": "shared"}


def test_a_split_prepare_job_computes_the_shared_crop_levels(tmp_path):
    """A prepare job of a match with crop_features 'shared' extracts the image's pyramid
    levels, so the match job finds every crop's features cached."""
    from service.prepare_split import preparation
    from service.worker import _run_prepare
    a, b = warmup_images()
    pipeline = Pipeline(cache=Cache(tmp_path / "cache"))
    opts = {"area": "dmesa", "matcher": "xfeat", "size": 160,
            "fusion_conf": {"crop_features": "shared"}}
    for image in (a, b):
        _run_prepare(pipeline, {"image": image, **preparation(opts)})
    pm = pipeline._part("matcher", "xfeat", None)
    extracted = sum(m.feature_stats["extractions"] for m in (pm, *pm._variants.values()))
    assert extracted >= 4  # each image's whole-image features and its 320 px level
    out = _run_match(pipeline, {"image0": a, "image1": b, "options": opts})
    assert out["cache_hits"]["features0"] and out["cache_hits"]["segmentation1"]
    assert sum(m.feature_stats["extractions"] for m in (pm, *pm._variants.values())) == extracted
