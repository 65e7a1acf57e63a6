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
    assert result.cache_hits == {} and result.areas == () and result.n_area_pairs == 0
    # the answer is plain matching's
    plain = match_whole(get_matcher(MATCHER), a, b, 640)
    assert np.array_equal(result.matches.points0, plain.points0)
    assert result.pose is not None and result.settings["area"] == "auto"
    assert result.settings["auto_conf"] == dict(default_conf)


def test_a_weak_pair_runs_dmesa_on_the_same_whole_image_match(tmp_path, weak):
    a, b, row = weak
    pipeline = Pipeline(cache=Cache(tmp_path))
    result = pipeline.match(a, b, area="auto", matcher=MATCHER, K0=row["K0"], K1=row["K1"])
    assert result.area_used == "dmesa"
    reason = result.auto_reason
    keys = {"n_inliers": "min_inliers", "inlier_ratio": "min_inlier_ratio",
            "coverage": "min_coverage"}
    assert reason["weak"], reason  # a figure below its threshold made the rule run the areas
    for name in reason["weak"]:
        assert reason["figures"][name] < reason["thresholds"][keys[name]]
    assert result.cache_hits == {"segmentation0": False, "segmentation1": False}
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
    # the fitted rule looks at the ratio and the coverage (min_inliers 0: not looked at)
    assert chosen == "dmesa" and set(reason["weak"]) == {"inlier_ratio", "coverage"}
    chosen, reason = decide(few, make_auto_conf({"min_inliers": 50}))
    assert chosen == "dmesa" and "n_inliers" in reason["weak"]
