"""``area="auto"`` on real pairs: a strong whole-image match skips the areas (and segments
nothing), a weak one runs them; the answer says what ran and why; bad settings are
ConfigErrors naming the field."""

import json

import numpy as np
import pytest

from a2pm.auto_area import decide, default_conf, evidence, make_auto_conf
from a2pm.cache import Cache
from a2pm.errors import ConfigError
from a2pm.image_io import read_image
from a2pm.pipeline import Pipeline, match_whole
from a2pm.point_matchers import get_matcher

MATCHER = "xfeat_lighterglue"


def _pair(data_dir, name: str, pair_id: str):
    root = data_dir / name
    for line in (root / "pairs.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["id"] == pair_id:
            return read_image(root / row["image0"]), read_image(root / row["image1"]), row
    raise KeyError(pair_id)


@pytest.fixture(scope="module")
def strong(data_dir):  # KITTI, consecutive frames: ~1000 F inliers over the whole image
    return _pair(data_dir, "kitti00", "kitti00_0_1")


@pytest.fixture(scope="module")
def weak(data_dir):  # temple, the object on black: ~80 inliers on a sixth of the image
    return _pair(data_dir, "temple", "temple_1_2")


def _segmenters(pipeline):
    return [p for p in pipeline.describe() if p["kind"] == "segmenter"]


def test_a_strong_pair_skips_the_areas_and_segments_nothing(tmp_path, strong):
    a, b, row = strong
    pipeline = Pipeline(cache=Cache(tmp_path))
    result = pipeline.match(a, b, area="auto", matcher=MATCHER, K0=row["K0"], K1=row["K1"])
    assert result.area_used == "none"
    reason = result.auto_reason
    assert reason["weak"] == [] and reason["area_used"] == "none"
    assert reason["figures"]["n_inliers"] >= reason["thresholds"]["min_inliers"]
    assert reason["thresholds"]["min_inliers"] == default_conf["min_inliers"]
    # no segmenter was built, nothing was segmented, no area stage ran
    assert _segmenters(pipeline) == []
    assert "segmentation" not in result.timings and "area_matching" not in result.timings
    # the whole-image features were computed by this match (cached now, per image)
    assert result.cache_hits == {"features0": False, "features1": False}
    assert result.areas == () and result.n_area_pairs == 0
    # the answer is plain matching's
    plain = match_whole(get_matcher(MATCHER), a, b, 640)
    assert np.array_equal(result.matches.points0, plain.points0)
    assert result.pose is not None and result.settings["area"] == "auto"
    # the pose is the whole-image match's, estimated once (for the rule's rotation too)
    from a2pm.geometry import pose_at_size
    again = pose_at_size(plain.points0, plain.points1, a.shape, b.shape, row["K0"], row["K1"], 640)
    assert np.allclose(result.pose.R, again.R, atol=1e-6) and "pose" in result.timings
    assert result.auto_reason["figures"]["rotation_deg"] is not None
    assert result.settings["auto_conf"] == dict(default_conf)


def test_a_weak_pair_runs_dmesa_on_the_same_whole_image_match(tmp_path, weak):
    a, b, row = weak
    pipeline = Pipeline(cache=Cache(tmp_path))
    result = pipeline.match(a, b, area="auto", matcher=MATCHER, K0=row["K0"], K1=row["K1"])
    assert result.area_used == "dmesa"
    reason = result.auto_reason
    keys = {"n_inliers": "min_inliers", "inlier_ratio": "min_inlier_ratio",
            "coverage": "min_coverage"}
    assert reason["weak"], reason  # a figure past its threshold made the rule run the areas
    for name in reason["weak"]:
        if name == "rotation_deg":
            assert reason["figures"][name] > reason["thresholds"]["max_rotation_deg"]
        else:
            assert reason["figures"][name] < reason["thresholds"][keys[name]]
    assert result.cache_hits == {"segmentation0": False, "segmentation1": False,
                                  "features0": False, "features1": False}
    assert len(_segmenters(pipeline)) == 1 and result.n_area_pairs > 0
    assert {"segmentation", "area_matching", "fusion"} <= set(result.timings)
    # the whole-image match was reused, not made again by the fusion
    assert "global_matching" not in result.timings
    # and the answer is DMESA's (its fusion would have made the same whole-image match)
    dmesa = pipeline.match(a, b, area="dmesa", matcher=MATCHER, K0=row["K0"], K1=row["K1"])
    assert dmesa.area_used == "dmesa" and dmesa.auto_reason is None
    assert np.array_equal(result.matches.points0, dmesa.matches.points0)
    assert [r.box0 for r in result.areas] == [r.box0 for r in dmesa.areas]


def test_the_rule_settings_and_mesa(tmp_path, strong):
    a, b, _ = strong
    pipeline = Pipeline(cache=Cache(tmp_path))
    result = pipeline.match(a, b, area="auto", matcher=MATCHER, size=320,
                            auto_conf={"min_inliers": 100000, "area": "mesa"})
    assert result.area_used == "mesa" and result.auto_reason["weak"] == ["n_inliers"]
    assert result.auto_reason["thresholds"]["min_inliers"] == 100000
    assert result.F is not None  # no K: a fundamental matrix, as for any area method


@pytest.mark.parametrize("conf, field", [
    ({"min_inlier": 3}, "auto_conf.min_inlier"),
    ({"area": "none"}, "auto_conf.area"),
    ({"min_inlier_ratio": 1.5}, "auto_conf.min_inlier_ratio"),
    ({"min_inliers": "many"}, "auto_conf.min_inliers"),
    ({"grid": 0}, "auto_conf.grid"),
    ({"max_rotation_deg": 200}, "auto_conf.max_rotation_deg"),
    ({"max_rotation_deg": "wide"}, "auto_conf.max_rotation_deg"),
])
def test_bad_rule_settings_name_the_field(conf, field):
    with pytest.raises(ConfigError) as info:
        make_auto_conf(conf)
    assert info.value.field == field


def test_auto_conf_needs_area_auto(strong):
    a, b, _ = strong
    with pytest.raises(ConfigError) as info:
        Pipeline().match(a, b, area="dmesa", auto_conf={"min_inliers": 5})
    assert info.value.field == "auto_conf"
    with pytest.raises(ConfigError) as info:
        Pipeline().match(a, b, area="automatic")
    assert info.value.field == "area" and "auto" in info.value.message


def test_evidence_and_decide_on_known_figures():
    from a2pm.point_matchers import Matches
    rng = np.random.default_rng(0)
    p0 = rng.uniform(0, 640, (400, 2)) * [1, 0.75]
    m = Matches(p0, p0 + [5.0, 0.0], np.full(400, 0.5))  # a pure translation: all inliers
    conf = make_auto_conf(None)
    fig = evidence(m, (480, 640, 3), (480, 640, 3), 640, conf)
    assert fig["n_matches"] == 400 and fig["n_inliers"] >= 390 and fig["coverage"] > 0.9
    assert fig["mean_confidence"] == pytest.approx(0.5)
    assert decide(fig, conf)[0] == "none"
    few = evidence(m.select(np.arange(5)), (480, 640, 3), (480, 640, 3), 640, conf)
    assert few["n_inliers"] == 0 and few["coverage"] == 0.0
    chosen, reason = decide(few, conf)
    # without K the fitted rule looks at the ratio and the coverage (min_inliers 0: not
    # looked at); with a rotation it looks at the rotation instead of the coverage
    assert fig["rotation_deg"] is None and few["rotation_deg"] is None  # no K given
    assert chosen == "dmesa" and set(reason["weak"]) == {"inlier_ratio", "coverage"}
    near, far = dict(few, rotation_deg=5.0), dict(few, rotation_deg=45.0)
    assert decide(near, conf)[1]["weak"] == ["inlier_ratio"]
    assert decide(far, conf)[1]["weak"] == ["inlier_ratio", "rotation_deg"]
    off = make_auto_conf({"max_rotation_deg": 180})  # the rotation off: the coverage again
    assert set(decide(far, off)[1]["weak"]) == {"inlier_ratio", "coverage"}
    chosen, reason = decide(few, make_auto_conf({"min_inliers": 50}))
    assert chosen == "dmesa" and "n_inliers" in reason["weak"]


@pytest.fixture(scope="module")
def wide(data_dir):  # Strecha fountain, views 0 and 4: 36 deg apart, a strong whole-image match
    return _pair(data_dir, "strecha", "fountain-P11_0_4")


def test_views_far_apart_run_the_areas_only_with_intrinsics(tmp_path, wide):
    """The rotation figure: the whole-image pose's angle (near the truth's), looked at only
    with K0 and K1; a wide baseline whose inlier figures pass runs DMESA for its angle."""
    from a2pm.geometry import rotation_error_deg
    a, b, row = wide
    truth = rotation_error_deg(np.asarray(row["T_0to1"])[:3, :3], np.eye(3))
    matches = match_whole(get_matcher(MATCHER), a, b, 640)
    conf = make_auto_conf(None)
    with_k = evidence(matches, a.shape, b.shape, 640, conf, row["K0"], row["K1"])
    assert abs(with_k["rotation_deg"] - truth) < 2.0, (with_k["rotation_deg"], truth)
    assert with_k["inlier_ratio"] >= conf["min_inlier_ratio"]  # the inliers alone: no areas
    chosen, reason = decide(with_k, conf)
    assert chosen == "dmesa" and reason["weak"] == ["rotation_deg"]
    without = evidence(matches, a.shape, b.shape, 640, conf)
    assert without["rotation_deg"] is None and decide(without, conf)[0] == "none"
    assert decide(with_k, make_auto_conf({"max_rotation_deg": 180}))[0] == "none"
    # through the pipeline: the same figures, so the same choice
    result = Pipeline(cache=Cache(tmp_path)).match(a, b, area="auto", matcher=MATCHER,
                                                   K0=row["K0"], K1=row["K1"])
    assert result.area_used == "dmesa" and result.auto_reason["weak"] == ["rotation_deg"]
    assert result.auto_reason["thresholds"]["max_rotation_deg"] == conf["max_rotation_deg"]
    assert result.n_area_pairs > 0
