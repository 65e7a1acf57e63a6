"""Area crops matched on their images' shared features (a2pm/fusion/shared.py) against the
per-crop extraction, on a real 1536 x 1024 Strecha pair, and the shared path's edge cases."""

import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.errors import ConfigError
from a2pm.fusion._conf import make_conf
from a2pm.fusion.matching import match_area_pairs_detailed
from a2pm.fusion.shared import ImageLevels, crop_features, level_sides, nearest_level
from a2pm.geometry import pose_error_deg
from a2pm.image_io import read_image
from a2pm.pipeline import Pipeline
from a2pm.point_matchers import get_matcher
from tests.conftest import manifest_rows

MATCHER = "xfeat_lighterglue"  # the cheapest learned matcher: the same path as ALIKED's


def counted(pm, what: str) -> int:
    """``feature_stats[what]`` of a matcher and its variants (the levels' keypoint budgets)."""
    return sum(m.feature_stats[what] for m in (pm, *pm._variants.values()))


@pytest.fixture(scope="module")
def strecha(data_dir):
    row = manifest_rows("strecha")[0]
    root = data_dir / "strecha"
    return read_image(root / row["image0"]), read_image(root / row["image1"]), row


def test_levels_double_from_the_whole_image_size_up_to_the_cap():
    assert level_sides((480, 640), 640, 1.0) == [640]             # native already
    assert level_sides((1024, 1536), 640, 1.0) == [640, 1280]     # never upsampled
    assert level_sides((480, 640), 640, 2.0) == [640, 1280]       # upsampled: 1.23 Mpx
    assert level_sides((360, 540), 640, 2.0) == [640, 1080]       # the cap, 1.7x the last
    # a photo's upsampled levels would be too large: the native one is the finest
    assert level_sides((1024, 1536), 640, 2.0) == [640, 1280]
    assert level_sides((968, 1296), 640, 2.0) == [640, 1280]
    assert level_sides((1024, 1400), 640, 1.0) == [640, 1280]     # 1400: under 1.25 x 1280
    assert level_sides((100, 120), 640, 1.0) == [640]             # the whole image's, always
    # a crop's zoom picks the level nearest in ratio: 1536 px long, zoom 0.42 -> 640 px
    assert nearest_level([640, 1280], 1536, 0.42) == 0
    assert nearest_level([640, 1280], 1536, 0.8) == 1


def test_crop_features_take_the_window_best_scores_first_in_its_frame():
    kp = np.array([[10, 10], [50, 60], [55, 65], [300, 10], [59, 79]], np.float32)
    feats = {"keypoints": kp, "scores": np.array([0.9, 0.2, 0.8, 1.0, 0.5], np.float32),
             "descriptors": np.arange(10, dtype=np.float32).reshape(5, 2),
             "image_size": np.array([400, 300], np.float32)}
    # level at scale 0.5 of the image: window (80, 100)-(120, 160) has its pixel centres at
    # level x 40..59, y 50..79: keypoints 1, 2, 4 (scores 0.2, 0.8, 0.5)
    inside = crop_features(feats, (0.5, 0.5), (80, 100, 120, 160), budget=None)
    assert np.allclose(inside["keypoints"], [[10, 10], [15, 15], [19, 29]])  # minus (40, 50)
    assert np.allclose(inside["image_size"], [20, 30])
    # a budget of 2 keeps the two best (0.8, 0.5), in their original order
    best = crop_features(feats, (0.5, 0.5), (80, 100, 120, 160), budget=2)
    assert np.allclose(best["scores"], [0.8, 0.5])
    assert np.allclose(best["descriptors"], feats["descriptors"][[2, 4]])
    # a window with no keypoints: empty arrays of the right shapes
    none = crop_features(feats, (0.5, 0.5), (400, 400, 500, 500), budget=8)
    assert none["keypoints"].shape == (0, 2) and none["descriptors"].shape == (0, 2)


def test_shared_crops_match_like_per_crop_extraction_on_a_real_pair(strecha):
    a, b, row = strecha
    pm = get_matcher(MATCHER)
    # the area pairs DMESA gives this pair, matched both ways on the same boxes
    pipe = Pipeline()
    found = pipe.match(a, b, area="dmesa", matcher=MATCHER, K0=row["K0"], K1=row["K1"])
    boxes = [(r.box0, r.box1) for r in found.areas]
    assert boxes
    shared = match_area_pairs_detailed(pm, a, b, boxes, size=640,
                                       conf={"crop_features": "shared"})
    extract = match_area_pairs_detailed(pm, a, b, boxes, size=640,
                                        conf={"crop_features": "extract"})
    for s, e in zip(shared, extract):
        assert s.crop0.image is None and e.crop0.image is not None
        assert s.crop0.window == e.crop0.window and s.crop1.window == e.crop1.window
        m = s.matches
        assert len(m) > 0.5 * len(e.matches) and len(m) > 100
        for pts, box in ((m.points0, s.box0), (m.points1, s.box1)):  # inside the boxes
            assert (pts[:, 0] >= box[0] - 0.5).all() and (pts[:, 0] <= box[2] - 0.5).all()
            assert (pts[:, 1] >= box[1] - 0.5).all() and (pts[:, 1] <= box[3] - 0.5).all()
    # the pose of the whole answer, both ways
    T = np.array(row["T_0to1"])
    errs = {}
    for mode in ("shared", "extract"):
        r = pipe.match(a, b, area="dmesa", matcher=MATCHER, K0=row["K0"], K1=row["K1"],
                       fusion_conf={"crop_features": mode})
        errs[mode] = max(pose_error_deg(r.pose, T))
    assert errs["shared"] < 5.0 and errs["shared"] < errs["extract"] + 2.0, errs


def test_an_image_is_extracted_once_per_level_for_every_pair_it_is_in(tmp_path, data_dir):
    rows = manifest_rows("strecha")
    first = rows[0]
    other = next(r for r in rows[1:] if r["image0"] == first["image0"])
    root = data_dir / "strecha"
    a, b, c = (read_image(root / first["image0"]), read_image(root / first["image1"]),
               read_image(root / other["image1"]))
    pipe = Pipeline(cache=Cache(tmp_path / "cache"))
    shared = {"crop_features": "shared"}
    assert ImageLevels(get_matcher(MATCHER), a, 640, make_conf(shared)).sides == [640, 1280]
    for image in (a, b, c):  # each image's whole-image features and levels, once
        assert pipe.prepare(image, "dmesa", matcher=MATCHER, fusion_conf=shared)["features"] \
            is False
    pm = pipe._part("matcher", MATCHER, None)

    def extracted():
        return counted(pm, "extractions")
    extractions = extracted()
    for other_image in (b, c):
        r = pipe.match(a, other_image, area="dmesa", matcher=MATCHER, fusion_conf=shared)
        assert r.cache_hits["features0"] is True and r.areas
    assert extracted() == extractions  # no pair extracted anything
    # per-crop extraction: every crop is a new image, extracted in every pair
    pipe.match(a, b, area="dmesa", matcher=MATCHER, fusion_conf={"crop_features": "extract"})
    assert extracted() > extractions


def test_a_blank_image_and_a_tiny_image_give_empty_or_few_matches_not_errors(strecha):
    a, _, _ = strecha
    pm = get_matcher("aliked_lightglue")
    blank = np.full((300, 400, 3), 128, np.uint8)  # no keypoint anywhere in a crop
    per = match_area_pairs_detailed(pm, a, blank, [((100, 100, 500, 500), (50, 50, 200, 200))],
                                    size=640, conf={"crop_features": "shared"})
    assert per[0].valid and len(per[0].matches) == 0
    tiny = np.ascontiguousarray(a[::40, ::40])  # 26 x 39: under ALIKED's budget's side
    per = match_area_pairs_detailed(pm, tiny, tiny, [((2, 2, 30, 20), (2, 2, 30, 20))],
                                    size=640, conf={"crop_features": "shared"})
    assert per[0].valid and len(per[0].matches) >= 0


def test_bad_crop_feature_settings_are_refused():
    with pytest.raises(ConfigError) as err:
        make_conf({"crop_features": "reuse"})
    assert err.value.field == "crop_features"
    with pytest.raises(ConfigError) as err:
        make_conf({"shared_max_scale": 0})
    assert err.value.field == "shared_max_scale"


def test_cached_levels_of_an_older_extraction_version_are_recomputed(tmp_path, strecha,
                                                                     monkeypatch):
    a, b, _ = strecha
    cache = Cache(tmp_path / "cache")
    boxes = [((200, 150, 900, 800), (300, 150, 1000, 800))]
    conf = {"crop_features": "shared"}
    first = get_matcher(MATCHER, cache=cache)
    old = match_area_pairs_detailed(first, a, b, boxes, size=640, conf=conf)[0].matches
    # the same code again: every level and the crop pair's matches come from the cache
    same = get_matcher(MATCHER, cache=cache)
    again = match_area_pairs_detailed(same, a, b, boxes, size=640, conf=conf)[0].matches
    assert counted(same, "extractions") == 0 and np.array_equal(again.points0, old.points0)
    # a new extraction version: nothing of the old one is read back, all is extracted anew
    monkeypatch.setattr(type(first), "features_version", "test-next")
    newer = get_matcher(MATCHER, cache=cache)
    fresh = match_area_pairs_detailed(newer, a, b, boxes, size=640, conf=conf)[0].matches
    assert counted(newer, "extractions") >= 2 and counted(newer, "hits") == 0
    assert np.array_equal(fresh.points0, old.points0)  # the same code: the same matches


def test_auto_crop_features_are_the_matchers_own():
    from a2pm.fusion.matching import uses_shared_features
    conf = make_conf(None)
    assert conf["crop_features"] == "auto"
    assert uses_shared_features(get_matcher("aliked_lightglue"), conf)
    for name in ("xfeat", "xfeat_star", "xfeat_lighterglue", "sift"):
        assert not uses_shared_features(get_matcher(name), conf), name
        assert uses_shared_features(get_matcher(name), make_conf({"crop_features": "shared"}))
    assert not uses_shared_features(get_matcher("aliked_lightglue"),
                                    make_conf({"crop_features": "extract"}))
