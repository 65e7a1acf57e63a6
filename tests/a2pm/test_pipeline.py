"""The A2PM pipeline end to end on real pairs, and its answers to bad input."""

import json

import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.errors import ConfigError, InputError
from a2pm.fusion import AreaFusion
from a2pm.geometry import pose_error_deg
from a2pm.image_io import read_image, resize_longer
from a2pm.pipeline import Pipeline, match_whole
from a2pm.point_matchers import get_matcher


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    return Pipeline(cache=Cache(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="module")
def rgbd_pair(data_dir):
    row = json.loads((data_dir / "rgbd" / "pairs.jsonl").read_text().splitlines()[0])
    root = data_dir / "rgbd"
    return read_image(root / row["image0"]), read_image(root / row["image1"]), row


def test_area_none_equals_plain_matching(pipeline, rgbd_pair):
    a, b, row = rgbd_pair
    result = pipeline.match(a, b, area="none", matcher="xfeat", size=480)
    plain = match_whole(get_matcher("xfeat"), a, b, 480)
    assert np.array_equal(result.matches.points0, plain.points0)
    assert np.array_equal(result.matches.points1, plain.points1)
    assert result.areas == () and result.pose is None and result.F is not None


def test_dmesa_end_to_end_pose_against_ground_truth(pipeline, rgbd_pair):
    a, b, row = rgbd_pair
    result = pipeline.match(a, b, area="dmesa", matcher="xfeat", size=480, K0=row["K0"], K1=row["K1"])
    assert 0 < len(result.areas) == min(result.n_area_pairs, AreaFusion.default_conf["max_areas"])
    for rec in result.areas:  # boxes inside the images, in their pixels
        assert 0 <= rec.box0[0] < rec.box0[2] <= a.shape[1] and 0 <= rec.box1[1] < rec.box1[3] <= b.shape[0]
    assert len(result.matches) > 200
    err_R, err_t = pose_error_deg(result.pose, np.array(row["T_0to1"]))
    assert max(err_R, err_t) < 15.0
    assert {"segmentation", "area_graph", "area_matching", "point_matching", "pose"} <= set(result.timings)
    # the second call reuses the cached segmentations and gives the same answer
    again = pipeline.match(a, b, area="dmesa", matcher="xfeat", size=480, K0=row["K0"], K1=row["K1"])
    assert again.cache_hits == {"segmentation0": True, "segmentation1": True,
                                "features0": True, "features1": True}
    assert np.array_equal(again.matches.points0, result.matches.points0)


def test_blank_images_give_zero_areas_and_a_well_formed_result(pipeline):
    blank = np.full((480, 640, 3), 90, np.uint8)
    result = pipeline.match(blank, blank, area="dmesa", matcher="sift")
    assert result.n_area_pairs == 0 and result.areas == ()
    assert result.fallback_used
    assert len(result.matches) == 0 and result.F is None


def test_identical_images(pipeline, rgbd_pair):
    a, _, row = rgbd_pair
    result = pipeline.match(a, a, area="dmesa", matcher="xfeat", size=480, K0=row["K0"], K1=row["K0"])
    assert len(result.matches) > 200
    d = np.linalg.norm(result.matches.points0 - result.matches.points1, axis=1)
    assert np.median(d) < 1.0


@pytest.mark.parametrize("kwargs,field", [
    ({"K0": np.eye(2), "K1": np.eye(3)}, "K0"),
    ({"K0": np.eye(3), "K1": np.zeros((3, 3))}, "K1"),
    ({"K0": np.eye(3)}, "K1"),
    ({"area": "magic"}, "area"),
    ({"matcher": "superglue"}, "matcher"),
    ({"size": 0}, "size"),
    ({"max_matches": -1}, "max_matches"),
    ({"estimator": "ransac"}, "estimator"),
    ({"estimator_threshold": -1.0}, "estimator_threshold"),
])
def test_bad_settings_are_clear_errors(pipeline, rgbd_pair, kwargs, field):
    a, b, _ = rgbd_pair
    with pytest.raises((InputError, ConfigError)) as exc:
        pipeline.match(a, b, **kwargs)
    assert exc.value.field == field


def test_prepare_fills_the_per_image_caches(tmp_path, rgbd_pair):
    a, b, _ = rgbd_pair
    pipeline = Pipeline(cache=Cache(tmp_path / "cache"))
    # the default matcher's features at the default size, then the segmentation
    assert pipeline.prepare(a, "dmesa") == {"features": False, "segmentation": False}
    assert pipeline.prepare(a, "dmesa") == {"features": True, "segmentation": True}
    assert pipeline.prepare(a, "none") == {"features": True}
    with pytest.raises(ConfigError):
        pipeline.prepare(a, "magic")
    pipeline.prepare(b, "dmesa")
    before = pipeline.cache.stats()
    result = pipeline.match(a, b, area="dmesa", matcher="xfeat", size=480)
    # the segmentations were prepared; XFeat's features at 480 were not (prepare used the
    # default matcher and size), and the answer says so per image
    assert result.cache_hits == {"segmentation0": True, "segmentation1": True,
                                 "features0": False, "features1": False}
    after = pipeline.cache.stats()
    # descriptor maps and area graphs were cached too: what was computed is XFeat's point
    # features (the whole images' and the crops', stored by content as the sparse matchers'
    # products) and DMESA's area crops of each image
    xfeat = pipeline._part("matcher", "xfeat", None)
    extracted = xfeat.feature_stats["extractions"]
    assert after["computes"] == before["computes"] + extracted + 2
    # prepared with the match's own matcher and size, the whole images' features are found
    c, d = a[::-1].copy(), b[::-1].copy()
    timings = {}
    assert pipeline.prepare(c, "dmesa", matcher="xfeat", size=480, timings=timings) == {
        "features": False, "segmentation": False}
    assert {"segmentation", "area_graph", "area_matching", "point_matching"} <= set(timings)
    stats = dict(xfeat.feature_stats)
    xfeat.features(resize_longer(c, 480)[0])  # what the match looks up: found, not extracted
    assert xfeat.feature_stats == {**stats, "hits": stats["hits"] + 1}


def test_the_area_graph_is_cached_and_equals_a_fresh_build(tmp_path, rgbd_pair):
    from a2pm.area_graph import AreaGraph
    a, _, _ = rgbd_pair
    first = Pipeline(cache=Cache(tmp_path / "cache"))
    graph, _ = first.graph(a)
    computes = first.cache.stats()["computes"]
    again, hit = first.graph(a)
    assert hit and first.cache.stats()["computes"] == computes  # neither segmented nor built
    segmentation, _ = first.segment(a)
    fresh = AreaGraph.build(segmentation.boxes, image_size=(a.shape[1], a.shape[0]))
    assert graph.to_dict() == again.to_dict() == fresh.to_dict()
    assert len(fresh.nodes_at_level(1)) > 0
    first.cache.close()
    # another process on the same directory finds it on disk
    other = Pipeline(cache=Cache(tmp_path / "cache"))
    assert other.graph(a)[0].to_dict() == fresh.to_dict()
    assert other.cache.stats()["computes"] == 0
    # without a cache it is built each time, the same
    assert Pipeline().graph(a)[0].to_dict() == fresh.to_dict()


def test_areas_of_unrelated_images_give_a_well_formed_result(pipeline, rgbd_pair, data_dir):
    """A desk against a street: whatever DMESA pairs up, GAM must not keep nonsense."""
    a = rgbd_pair[0]
    row = json.loads((data_dir / "kitti00" / "pairs.jsonl").read_text().splitlines()[0])
    street = read_image(data_dir / "kitti00" / row["image0"])
    result = pipeline.match(a, street, area="dmesa", matcher="xfeat", size=480)
    assert len(result.areas) <= AreaFusion.default_conf["max_areas"]
    assert sum(r.kept for r in result.areas) == 0 and result.fallback_used
    assert result.matches.points1[:, 0].max() < street.shape[1] if len(result.matches) else True


@pytest.mark.parametrize("estimator", ["opencv", "poselib"])
def test_estimator_option_end_to_end(pipeline, rgbd_pair, estimator):
    a, b, row = rgbd_pair
    r = pipeline.match(a, b, area="none", matcher="xfeat", size=480, K0=row["K0"], K1=row["K1"],
                       estimator=estimator)
    assert r.settings["estimator"] == estimator and r.settings["estimator_threshold"] is None
    assert max(pose_error_deg(r.pose, np.array(row["T_0to1"]))) < 10.0
    assert r.pose.inliers.shape == (len(r.matches),) and r.pose.n_inliers > 50
    f = pipeline.match(a, b, area="none", matcher="xfeat", size=480, estimator=estimator,
                       estimator_threshold=2.0)
    assert f.F.shape == (3, 3) and f.F_inliers.sum() > 50


def test_xfeat_star_segments_with_its_own_cpu_preset(tmp_path, rgbd_pair):
    """XFeat*'s areas use MobileSAM's balanced preset on the CPU (the LightGlue matchers keep
    the CPU default, fast); a preset the caller names wins."""
    image0 = rgbd_pair[0]
    pipe = Pipeline(device="cpu", cache=Cache(tmp_path / "c"))
    star = pipe._part("matcher", "xfeat_star", None)
    lg = pipe._part("matcher", "xfeat_lighterglue", None)
    assert pipe._segmenter_conf(star, None, None) == {"preset": "balanced"}
    assert pipe._segmenter_conf(star, None, {"preset": "fast"}) == {"preset": "fast"}
    assert pipe._segmenter_conf(lg, None, None) is None
    pipe.prepare(image0, area="dmesa", matcher="xfeat_star", size=320)
    segmenters = [p for p in pipe.describe() if p["kind"] == "segmenter"]
    assert [s["conf"].get("preset") for s in segmenters] == ["balanced"], segmenters
