"""Crop E -> C, point matching inside areas, GAM and global collection (SPEC 6).

Synthetic two-view geometry for GAM (known cameras, so the right answer is known), and
a real KITTI pair with real matchers judged against the true epipolar geometry.
"""

import numpy as np
import pytest
import cv2

from a2pm.errors import ConfigError, InputError
from a2pm.fusion import (AreaFusion, crop_area, crop_window, dedupe_matches, default_conf,
                         expand_box_to_aspect, geometric_area_matching, match_area_pairs,
                         match_area_pairs_detailed, occupancy, union_area)
from a2pm.geometry import estimate_fundamental, fundamental_from_pose, sampson_distance
from a2pm.image_io import read_image
from a2pm.point_matchers import Matches, get_matcher
from a2pm.point_matchers.sift import SIFTMatcher
from a2pm.pipeline import match_whole

W, H = 640, 480


# ---------------------------------------------------------------- crop E -> C

def test_defaults_state_the_paper_and_spec_values():
    assert default_conf["phi"] == 3.5 and default_conf["min_matches"] == "auto"
    assert default_conf["f_threshold_px"] == 1.0 and default_conf["occupancy"] == 0.6
    assert default_conf["global_factor"] == 2.0 and default_conf["crop_scale"] == 1.2
    assert default_conf["size"] == 480 and default_conf["aspect_ratio"] == 1.0


@pytest.mark.parametrize("box,expected", [
    ((0, 0, 100, 50), (0, 0, 120, 120)),            # top-left corner: centre moved right/down
    ((600, 440, 640, 480), (592, 432, 640, 480)),   # bottom-right corner: 48x48, moved left/up
    ((300, 0, 340, 200), (200, 0, 440, 240)),       # tall box at the top: widened, moved down
])
def test_crop_box_at_the_border_is_scaled_square_and_inside(box, expected):
    e = expand_box_to_aspect(box, W, H, aspect_ratio=1.0, scale=1.2)
    np.testing.assert_allclose(e, expected, atol=1e-9)
    assert e[2] - e[0] == pytest.approx(e[3] - e[1])                      # square
    assert e[2] - e[0] == pytest.approx(1.2 * max(box[2] - box[0], box[3] - box[1]))
    assert e[0] >= 0 and e[1] >= 0 and e[2] <= W and e[3] <= H             # inside the image
    assert e[0] <= box[0] and e[1] <= box[1] and e[2] >= box[2] and e[3] >= box[3]


def test_crop_box_inside_keeps_its_centre_and_other_aspects():
    e = expand_box_to_aspect((200, 200, 300, 250), W, H, aspect_ratio=4 / 3, scale=1.2)
    np.testing.assert_allclose(e, (190, 180, 310, 270))                     # 120 x 90, centre kept
    np.testing.assert_allclose(expand_box_to_aspect((200, 200, 300, 250), W, H, scale=1.0),
                               (200, 175, 300, 275))


@pytest.mark.parametrize("box", [(-50, -20, 700, 300), (0, 200, 640, 260), (10, 10, 630, 470)])
def test_crop_box_larger_than_the_image_is_clipped(box):
    np.testing.assert_allclose(expand_box_to_aspect(box, W, H), (0, 0, W, H))
    c = crop_area(np.zeros((H, W), np.uint8), box)
    assert c.window == (0, 0, W, H) and c.image.shape == (480, 480)
    assert c.scale == pytest.approx((W / 480, H / 480))


def test_crop_window_is_integer_inside_and_keeps_sides():
    assert crop_window((0.4, 10.6, 120.4, 130.6), W, H) == (0, 11, 120, 131)
    assert crop_window((520.7, 0, 640.7, 120), W, H) == (520, 0, 640, 120)
    assert crop_window((-3, -3, 900, 900), W, H) == (0, 0, W, H)


def _dot_image(x, y, sigma=3.0, shape=(H, W)):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return (250 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma ** 2))).astype(np.uint8)


def _centroid(image):
    g = image.astype(np.float64) if image.ndim == 2 else image.mean(axis=2)
    g = np.where(g > 0.1 * g.max(), g, 0.0)
    yy, xx = np.mgrid[:g.shape[0], :g.shape[1]]
    return np.array([(g * xx).sum() / g.sum(), (g * yy).sum() / g.sum()])


@pytest.mark.parametrize("box,size,fit", [
    ((280, 160, 330, 200), 480, "stretch"),   # 72x72 window upscaled 6.7x (bilinear)
    ((60, 40, 560, 420), 480, "stretch"),     # 600x600 clipped to 600x480, anisotropic
    ((100, 60, 420, 300), 240, "stretch"),    # 384x384 downscaled 1.6x (area)
    ((60, 40, 560, 420), 480, "pad"),         # 600x480 -> 480x384 + padding
    ((250, 150, 330, 200), 640, "stretch"),
])
def test_coordinate_map_round_trip_with_a_drawn_dot(box, size, fit):
    dot = np.array([301.0, 177.0])
    img = _dot_image(*dot)
    c = crop_area(np.dstack([img] * 3), box, size=size, fit=fit)
    assert c.image.shape == (size, size, 3)
    seen = _centroid(c.image)
    found = c.to_full(seen[None])[0]
    assert np.abs(found - dot).max() < 0.06, (found, c)
    # without the half-pixel terms the map would be off by more (the test can tell)
    naive = seen * np.array(c.scale) + np.array(c.window[:2])
    assert np.abs(naive - dot).max() > 0.1
    np.testing.assert_allclose(c.to_crop(c.to_full(np.array([[3.5, 7.25]]))), [[3.5, 7.25]])
    wx0, wy0, wx1, wy1 = c.window
    assert c.content == ((size, size) if fit == "stretch" else (480, 384))
    assert c.scale == pytest.approx(((wx1 - wx0) / c.content[0], (wy1 - wy0) / c.content[1]))


def test_degenerate_box_cannot_be_cropped():
    with pytest.raises(InputError):
        expand_box_to_aspect((10, 10, 10, 50), W, H)


# ---------------------------------------------------------------- boxes

def test_union_area_and_occupancy_are_exact():
    assert union_area([(0, 0, 10, 10), (5, 5, 15, 15)]) == pytest.approx(175.0)
    assert union_area([(0, 0, 10, 10), (2, 2, 4, 4)]) == pytest.approx(100.0)
    assert union_area([]) == 0.0
    assert occupancy([(-10, -10, 320, 480), (300, 0, 700, 240)], W, H) == pytest.approx(
        (320 * 480 + 320 * 240) / (W * H))


def test_dedupe_keeps_the_most_confident_of_a_cell():
    m = Matches([[10.2, 5.0], [10.4, 5.1], [50, 50]], [[20.0, 5.0], [19.8, 4.9], [60, 60]],
                [0.2, 0.9, 0.5])
    d = dedupe_matches(m, 1.0)
    assert len(d) == 2 and d.confidence.tolist() == [0.9, 0.5]
    assert len(dedupe_matches(m, 0.0)) == 3


# ---------------------------------------------------------------- GAM, synthetic geometry

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _rot(yaw, pitch=0.0):
    return cv2.Rodrigues(np.array([pitch, yaw, 0.0]))[0]


def _project(X, R, t):
    x = (X @ R.T + t) @ K.T
    return x[:, :2] / x[:, 2:]


class Scene:
    """3D points seen by camera 0 (identity), camera 1 (the true pose) and camera 2 (a wrong
    pose that makes a geometrically consistent but wrong area)."""

    def __init__(self, seed=0):
        self.rng = np.random.default_rng(seed)
        n = 20000
        X = np.stack([self.rng.uniform(-6, 6, n), self.rng.uniform(-4.5, 4.5, n),
                      self.rng.uniform(6, 14, n)], axis=1)
        self.R1, self.t1 = _rot(0.05, 0.01), np.array([-0.6, 0.05, 0.1])
        self.F1 = fundamental_from_pose(self.R1, self.t1, K, K)
        self.p0 = _project(X, np.eye(3), np.zeros(3))
        self.p1 = _project(X, self.R1, self.t1)
        self.p2 = _project(X, _rot(-0.15, 0.05), np.array([0.3, -0.4, 0.5]))

    @staticmethod
    def _on(p):
        return (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)

    def area(self, box0, wrong=False, count=300, noise=0.3):
        q = self.p2 if wrong else self.p1
        inside = ((self.p0[:, 0] >= box0[0]) & (self.p0[:, 0] < box0[2])
                  & (self.p0[:, 1] >= box0[1]) & (self.p0[:, 1] < box0[3]))
        idx = np.nonzero(inside & self._on(self.p0) & self._on(q))[0][:count]
        a = self.p0[idx] + self.rng.normal(0, noise, (len(idx), 2))
        b = q[idx] + self.rng.normal(0, noise, (len(idx), 2))
        box1 = (b[:, 0].min() - 2, b[:, 1].min() - 2, b[:, 0].max() + 3, b[:, 1].max() + 3)
        return Matches(a, b, np.full(len(a), 0.8)), (tuple(box0), box1)

    def global_matches(self, n_good=2000, n_bad=1000, noise=0.3):
        idx = np.nonzero(self._on(self.p0) & self._on(self.p1))[0][-n_good:]
        good = Matches(self.p0[idx] + self.rng.normal(0, noise, (len(idx), 2)),
                       self.p1[idx] + self.rng.normal(0, noise, (len(idx), 2)), np.full(len(idx), 0.5))
        bad = Matches(self.rng.uniform(0, [W, H], (n_bad, 2)), self.rng.uniform(0, [W, H], (n_bad, 2)),
                      np.full(n_bad, 0.5))
        return good, bad


GOOD_BOXES = [(20, 20, 220, 200), (400, 40, 620, 260), (150, 260, 400, 470)]


@pytest.fixture()
def scene():
    return Scene()


def _split(parts):
    return [p[0] for p in parts], [p[1] for p in parts]


class Counter:
    """Global matches handed over lazily; counts whether GAM asked for them."""

    def __init__(self, matches):
        self.matches, self.calls = matches, 0

    def __call__(self):
        self.calls += 1
        return self.matches


def test_gam_drops_the_wrong_area_and_keeps_the_rest(scene):
    ms, boxes = _split([scene.area(b) for b in GOOD_BOXES] + [scene.area((300, 150, 500, 350), True)])
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), conf={"occupancy": 0.0})
    assert [a.status for a in r.areas] == ["kept", "kept", "kept", "inconsistent"]
    assert r.kept == (0, 1, 2) and not r.fallback_used and not r.global_collected
    d = [a.mean_sampson for a in r.areas]
    assert all(0 < x < 1.0 for x in d) and r.tau == pytest.approx(3.5 * np.mean(d))
    assert all(a.consistency <= r.tau for a in r.areas[:3]) and r.areas[3].consistency > 10 * r.tau
    assert all(a.n_matches == 300 and a.n_inliers > 250 for a in r.areas)
    # the fused matches are the kept areas' inliers, true to the real geometry
    assert 750 < len(r.matches) <= 900
    assert np.percentile(sampson_distance(scene.F1, r.matches.points0, r.matches.points1), 99) < 1.5


def test_pooled_mean_consistency_lets_one_wrong_area_sink_all(scene):
    """SPEC 6 step 3 read literally (pooled mean): why the default is the median."""
    ms, boxes = _split([scene.area(b) for b in GOOD_BOXES] + [scene.area((300, 150, 500, 350), True)])
    glob = scene.global_matches()[0]
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob, conf={"consistency": "mean"})
    assert not any(a.kept for a in r.areas) and r.fallback_used and r.matches is glob


@pytest.mark.parametrize("min_inliers,status", [(100, "few_inliers"), (0, "inconsistent")])
def test_random_matches_area_is_not_kept(scene, min_inliers, status):
    ms, boxes = _split([scene.area(b) for b in GOOD_BOXES])
    rng = np.random.default_rng(1)
    ms.append(Matches(rng.uniform(300, 500, (300, 2)), rng.uniform(100, 300, (300, 2)), np.ones(300)))
    boxes.append(((300, 300, 500, 500), (100, 100, 300, 300)))
    r = geometric_area_matching(ms, boxes, (H, W), (H, W),
                                conf={"occupancy": 0.0, "min_inliers": min_inliers})
    assert r.kept == (0, 1, 2) and r.areas[3].status == status
    assert 8 <= r.areas[3].n_inliers < 100       # MAGSAC++ fits some F to random matches


def test_fallback_when_no_area_has_more_than_100_matches(scene):
    ms, boxes = _split([scene.area(b, count=100) for b in GOOD_BOXES])
    glob = Counter(scene.global_matches()[0])
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert [a.status for a in r.areas] == ["few_matches"] * 3 and r.tau is None
    assert r.fallback_used and r.matches is glob.matches and glob.calls == 1
    assert all(a.mean_sampson is None and a.consistency is None for a in r.areas)
    # more than 100 is the rule: 101 matches suffice
    ms, boxes = _split([scene.area(b, count=101) for b in GOOD_BOXES])
    assert not geometric_area_matching(ms, boxes, (H, W), (H, W), conf={"min_inliers": 0}).fallback_used


@pytest.mark.parametrize("pairs", [[], None, np.zeros((0, 2, 4))])
def test_no_area_pairs_returns_the_global_matches(scene, pairs):
    glob = scene.global_matches()[0]
    r = geometric_area_matching([], [], (H, W), (H, W), glob)
    assert r.fallback_used and r.matches is glob and r.areas == ()
    assert len(geometric_area_matching([], [], (H, W), (H, W)).matches) == 0  # nothing at all
    r = AreaFusion()(SIFTMatcher(), _dot_image(300, 200), _dot_image(310, 200), pairs, glob)
    assert r.fallback_used and r.matches is glob


def test_global_collection_adds_only_consistent_matches(scene):
    ms, boxes = _split([scene.area(b) for b in GOOD_BOXES[:2]])
    good, bad = scene.global_matches()
    glob = Counter(Matches(np.concatenate([good.points0, bad.points0]),
                           np.concatenate([good.points1, bad.points1]),
                           np.concatenate([good.confidence, bad.confidence])))
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert r.kept == (0, 1) and max(r.occupancy0, r.occupancy1) <= 0.6
    assert r.global_collected and glob.calls == 1
    added = r.matches.select(slice(len(r.matches) - r.n_global_added, None))
    assert np.percentile(sampson_distance(scene.F1, added.points0, added.points1), 99) < 2.0
    from_bad = np.isin(added.points0[:, 0], bad.points0[:, 0]).sum()
    from_good = np.isin(added.points0[:, 0], good.points0[:, 0]).sum()
    assert from_good >= 0.6 * len(good) and from_bad <= 0.02 * len(bad)
    # areas covering more than the occupancy ratio of both images: no collection; the global
    # matches are asked for once (the consensus F), and not at all by the "median" consistency
    for consistency, calls in (("consensus", 1), ("median", 0)):
        glob.calls = 0
        # fixed thresholds: "auto" ones count the global matches, which asks for them
        r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob,
                                    conf={"occupancy": 0.05, "consistency": consistency,
                                          "min_matches": 100, "min_inliers": 100})
        assert not r.global_collected and r.n_global_added == 0 and glob.calls == calls


def test_overlapping_areas_do_not_duplicate_matches(scene):
    m, (b0, b1) = scene.area(GOOD_BOXES[0])
    m2, pair2 = scene.area(GOOD_BOXES[1])
    r = geometric_area_matching([m, m, m2], [(b0, b1), (b0, b1), pair2], (H, W), (H, W),
                                conf={"occupancy": 0.0})
    assert r.kept == (0, 1, 2)
    assert len(r.matches) == r.areas[0].n_inliers + r.areas[2].n_inliers
    keys = np.round(np.concatenate([r.matches.points0, r.matches.points1], axis=1))
    assert len(np.unique(keys, axis=0)) == len(r.matches)


def test_bad_settings_and_inputs_raise_clear_errors(scene):
    with pytest.raises(ConfigError):
        AreaFusion({"phii": 3.5})
    with pytest.raises(ConfigError):
        AreaFusion({"fit": "squash"})
    with pytest.raises(ConfigError):
        AreaFusion({"occupancy": 1.5})
    m, pair = scene.area(GOOD_BOXES[0])
    with pytest.raises(InputError):
        geometric_area_matching([m], [pair, pair], (H, W), (H, W))
    with pytest.raises(InputError):
        geometric_area_matching([(m.points0, m.points1)], [pair], (H, W), (H, W))
    with pytest.raises(InputError):
        geometric_area_matching([m], [(pair[0], (1, 2))], (H, W), (H, W))
    with pytest.raises(InputError):
        geometric_area_matching([m], [pair], (H, W), (H, W), global_matches=lambda: "nope",
                                conf={"occupancy": 1.0})


# ---------------------------------------------------------------- real images, real matchers

@pytest.fixture(scope="module")
def kitti(data_dir, kitti_rows):
    row = kitti_rows[0]
    img0 = read_image(data_dir / "kitti00" / row["image0"])
    img1 = read_image(data_dir / "kitti00" / row["image1"])
    T = np.array(row["T_0to1"])
    F = fundamental_from_pose(T[:3, :3], T[:3, 3], np.array(row["K0"]), np.array(row["K1"]))
    return img0, img1, F


def _grow(box, s, c=(607.0, 185.0)):
    """The area a forward-moving camera sees in the next frame: scaled about the focus of expansion."""
    return tuple(c[i % 2] + (v - c[i % 2]) * s for i, v in enumerate(box))


KITTI_PAIRS = [((100, 60, 450, 360), _grow((100, 60, 450, 360), 1.05)),
               ((700, 40, 1100, 330), _grow((700, 40, 1100, 330), 1.05))]


class CountingSIFT(SIFTMatcher):
    """The real SIFT matcher, recording how the fusion batches its crops."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.batches = []

    def match_batch(self, pairs):
        self.batches.append([(a.shape, b.shape) for a, b in pairs])
        return super().match_batch(pairs)


def test_area_matches_are_in_full_image_pixels_and_true(kitti):
    img0, img1, F = kitti
    matcher = CountingSIFT()
    per = match_area_pairs_detailed(matcher, img0, img1, KITTI_PAIRS, size=480)
    assert matcher.batches == [[((480, 480), (480, 480))] * 2]      # one batch, same-size crops
    for r, (b0, b1) in zip(per, KITTI_PAIRS):
        m = r.matches
        assert r.valid and len(m) > 200 and len(m) < r.n_raw      # matches outside the areas dropped
        assert (m.points0[:, 0] >= b0[0] - 0.5).all() and (m.points0[:, 0] <= b0[2] - 0.5).all()
        assert (m.points1[:, 1] >= max(b1[1], 0) - 0.5).all() and (m.points1[:, 1] <= b1[3] - 0.5).all()
        assert np.mean(sampson_distance(F, m.points0, m.points1) < 2.0) > 0.95
    # "crop" keeps everything inside the crop windows instead
    wide = match_area_pairs(SIFTMatcher(), img0, img1, KITTI_PAIRS, conf={"inside": "crop"})
    assert all(len(w) > len(r.matches) for w, r in zip(wide, per))


def test_end_to_end_fusion_on_kitti_agrees_with_the_true_geometry(kitti):
    img0, img1, F = kitti
    r = AreaFusion()(get_matcher("xfeat", device="cpu"), img0, img1, KITTI_PAIRS)
    assert r.kept == (0, 1) and not r.fallback_used
    assert r.global_collected and r.n_global_added > 100          # the areas cover < 60% of image 0
    assert len(r.matches) > 1500
    assert (r.matches.points0[:, 0] <= img0.shape[1] - 0.5).all()
    assert np.mean(sampson_distance(F, r.matches.points0, r.matches.points1) < 2.0) > 0.95
    assert r.areas[0].window0 is not None and r.to_dict()["areas"][0]["status"] == "kept"


def test_degenerate_boxes_are_skipped_not_fatal(kitti):
    img0, img1, _ = kitti
    pairs = [KITTI_PAIRS[0], ((300, 100, 300, 200), (300, 100, 340, 200)),
             ((2000, 0, 2100, 100), (0, 0, 50, 50)), ((np.nan, 0, 10, 10), (0, 0, 10, 10))]
    r = AreaFusion({"max_areas": None, "select_overlap": 1.0, "min_support": None})(
        SIFTMatcher(), img0, img1, pairs)
    assert [a.status for a in r.areas][1:] == ["invalid_box"] * 3
    assert r.areas[0].kept and not r.fallback_used
    # with the support screen (default) they are not even matched: no match joins them
    r = AreaFusion({"max_areas": None, "select_overlap": 1.0})(SIFTMatcher(), img0, img1, pairs)
    assert r.screened == (0,) and len(r.areas) == 1 and r.areas[0].kept
    with pytest.raises(InputError):
        match_area_pairs(SIFTMatcher(), img0, img1, [((0, 0, 10), (0, 0, 10, 10))])
    with pytest.raises(InputError):
        match_area_pairs(SIFTMatcher(), img0, img1, [42])


# ---------------------------------------------------------------- which pairs get matched

class _Scored:
    def __init__(self, box0, box1, score):
        self.box0, self.box1, self.score = box0, box1, score


def test_selection_takes_best_scores_skips_nested_boxes_and_caps():
    from a2pm.fusion.select import containment, select_area_pairs
    pairs = [_Scored((0, 0, 100, 100), (0, 0, 100, 100), 0.5),
             _Scored((10, 10, 60, 60), (300, 300, 350, 350), 0.9),   # inside pair 0 in image 0
             _Scored((200, 0, 300, 100), (200, 0, 300, 100), 0.7),
             _Scored((400, 0, 500, 100), (205, 5, 295, 95), 0.8),    # inside pair 2 in image 1
             _Scored((0, 300, 100, 400), (0, 300, 100, 400), 0.1)]
    assert select_area_pairs(pairs, None, 0.5) == [1, 3, 4]          # 1 beats 0, 3 beats 2
    assert select_area_pairs(pairs, 2, 0.5) == [1, 3]                # the two best
    assert select_area_pairs(pairs, None, 1.0) == [0, 1, 2, 3, 4]    # nothing is "more than" 1
    assert select_area_pairs([], 2, 0.5) == [] and select_area_pairs(None, 2, 0.5) == []
    # plain box pairs have no score: input order decides
    assert select_area_pairs([(p.box0, p.box1) for p in pairs], 2, 0.5) == [0, 2]
    c = containment(np.array([p.box0 for p in pairs]))
    assert c[0, 1] == 1.0 and c[1, 0] == 1.0 and c[0, 2] == 0.0


def test_fusion_matches_only_the_selected_pairs(kitti):
    img0, img1, _ = kitti
    matcher = CountingSIFT()
    nested = (tuple(v + 20 for v in KITTI_PAIRS[0][0][:2]) + tuple(v - 20 for v in KITTI_PAIRS[0][0][2:]),
              KITTI_PAIRS[0][1])
    pairs = [_Scored(*KITTI_PAIRS[0], 0.9), _Scored(*nested, 0.8), _Scored(*KITTI_PAIRS[1], 0.7)]
    r = AreaFusion({"max_areas": 4})(matcher, img0, img1, pairs)
    assert len(matcher.batches[0]) == 2 and len(r.areas) == 2       # the nested pair is skipped
    assert r.areas[1].box0 == tuple(float(v) for v in KITTI_PAIRS[1][0])
    assert [a.score for a in r.areas] == [0.9, 0.7]                 # the area matcher's scores
    assert AreaFusion()(SIFTMatcher(), img0, img1, KITTI_PAIRS[:1]).areas[0].score is None
    r = AreaFusion({"max_areas": 1})(CountingSIFT(), img0, img1, pairs)
    assert len(r.areas) == 1 and r.areas[0].box0 == tuple(float(v) for v in KITTI_PAIRS[0][0])
    with pytest.raises(ConfigError):
        AreaFusion({"max_areas": 0})
    with pytest.raises(ConfigError):
        AreaFusion({"select_overlap": 0})


# ---------------------------------------------------------------- consistency modes

def test_global_consistency_drops_a_wrong_area_that_outnumbers_the_right_ones(scene):
    """A wrong area with more matches than all right ones together: judged against the
    whole-image F it is dropped; pooled with the areas ("consensus") it decides the F."""
    parts = [scene.area(b, count=150) for b in GOOD_BOXES]
    parts.append(scene.area((250, 120, 560, 420), True, count=1500))
    ms, boxes = _split(parts)
    good, bad = scene.global_matches(n_good=600, n_bad=200)
    glob = Matches(np.concatenate([good.points0, bad.points0]),
                   np.concatenate([good.points1, bad.points1]),
                   np.concatenate([good.confidence, bad.confidence]))
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert r.kept == (0, 1, 2) and r.areas[3].status == "inconsistent"
    d = sampson_distance(scene.F1, r.matches.points0, r.matches.points1)
    assert np.mean(d < 2.0) > 0.95
    pooled = geometric_area_matching(ms, boxes, (H, W), (H, W), glob, conf={"consistency": "consensus"})
    assert 3 in pooled.kept and not set(pooled.kept) >= {0, 1, 2}


def test_a_weak_whole_image_f_gives_way_to_the_consensus(scene):
    """A hard pair: 12 right whole-image matches among 40 random ones.  Their F is no judge;
    with the areas pooled in, the right areas are kept and the result follows the truth."""
    ms, boxes = _split([scene.area(b, count=150) for b in GOOD_BOXES])
    good, bad = scene.global_matches(n_good=12, n_bad=40)
    glob = Matches(np.concatenate([good.points0, bad.points0]),
                   np.concatenate([good.points1, bad.points1]),
                   np.concatenate([good.confidence, bad.confidence]))
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert r.kept == (0, 1, 2) and not r.fallback_used
    assert np.mean(sampson_distance(scene.F1, r.matches.points0, r.matches.points1) < 2.0) > 0.9
    from a2pm.fusion.gam import _consensus
    assert _consensus([], glob, 1.0, 14) is None          # 12 right ones cannot make 14 inliers


def test_one_kept_area_collects_global_matches_by_the_whole_image_geometry(scene):
    """A single small area: its own F_i extrapolates badly; F_g screens the global matches."""
    ms, boxes = _split([scene.area((20, 20, 140, 120), count=300)])
    good, bad = scene.global_matches()
    glob = Matches(np.concatenate([good.points0, bad.points0]),
                   np.concatenate([good.points1, bad.points1]),
                   np.concatenate([good.confidence, bad.confidence]))
    r = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert r.kept == (0,) and r.global_collected
    added = r.matches.select(slice(len(r.matches) - r.n_global_added, None))
    assert len(added) >= 0.6 * len(good)
    assert np.mean(sampson_distance(scene.F1, added.points0, added.points1) < 2.0) > 0.97


def test_screen_kept_keeps_only_area_matches_the_whole_image_geometry_accepts(scene):
    parts = [scene.area(b, noise=0.8) for b in GOOD_BOXES]
    ms, boxes = _split(parts)
    good, _ = scene.global_matches(n_good=800, n_bad=0, noise=0.2)
    conf = {"occupancy": 0.0, "phi": 1.5}   # a tight tau, so that the screen has work to do
    plain = geometric_area_matching(ms, boxes, (H, W), (H, W), good, conf=conf)
    screened = geometric_area_matching(ms, boxes, (H, W), (H, W), good,
                                       conf={**conf, "screen_kept": True})
    assert plain.kept == screened.kept == (0, 1, 2)
    F_g = estimate_fundamental(good.points0, good.points1)[0]
    d = sampson_distance(F_g, screened.matches.points0, screened.matches.points1)
    assert d.max() <= screened.tau + 1e-9
    assert 0.5 * len(plain.matches) < len(screened.matches) < len(plain.matches)


def test_sparse_matcher_areas_of_80_matches_are_kept_with_auto_thresholds(scene):
    """A sparse matcher: 80 correct matches per area pair and 500 whole-image matches.  SPEC
    6's fixed 100 falls back to the whole image; "auto" (5 % of 500 -> the floor of 20)
    keeps every area and collects the consistent global matches."""
    ms, boxes = _split([scene.area(b, count=80) for b in GOOD_BOXES])
    good, bad = scene.global_matches(n_good=400, n_bad=100)
    glob = Matches(np.concatenate([good.points0, bad.points0]),
                   np.concatenate([good.points1, bad.points1]), np.full(500, 0.5))
    fixed = geometric_area_matching(ms, boxes, (H, W), (H, W), glob,
                                    conf={"min_matches": 100, "min_inliers": 100})
    assert fixed.fallback_used and {a.status for a in fixed.areas} == {"few_matches"}
    auto = geometric_area_matching(ms, boxes, (H, W), (H, W), glob)
    assert auto.kept == (0, 1, 2) and not auto.fallback_used
    assert np.percentile(sampson_distance(scene.F1, auto.matches.points0, auto.matches.points1),
                         95) < 1.5
    from a2pm.fusion.gam import match_thresholds
    conf = {"min_matches": "auto", "min_inliers": "auto"}
    assert match_thresholds(conf, glob, 3) == (25, 16)
    assert match_thresholds(conf, Matches.empty(), 3) == (20, 13)
    assert match_thresholds(conf, scene.global_matches(n_good=4000)[0], 3) == (100, 66)
    with pytest.raises(ConfigError) as e:
        AreaFusion({"min_matches": "many"})
    assert e.value.field == "min_matches"


def test_selection_by_whole_image_support_prefers_the_right_pair(scene):
    from a2pm.area_matchers.base import AreaMatch
    from a2pm.fusion.select import match_support, select_area_pairs
    glob = scene.global_matches(n_good=1500, n_bad=0)[0]
    right = scene.area(GOOD_BOXES[0])[1]
    wrong = (GOOD_BOXES[0], (400.0, 300.0, 600.0, 470.0))     # box1 on another part of image 1
    empty = ((0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 1.0, 1.0))      # no match in either box
    sup = match_support([right, wrong, empty], glob)
    assert sup[0] > 0.9 and sup[1] < 0.1 and sup[2] == 0.5
    pairs = [AreaMatch(*wrong, 0.9, "0to1"), AreaMatch(*right, 0.6, "0to1")]
    assert select_area_pairs(pairs, 1, 0.5) == [0]                        # by score: the wrong one
    assert select_area_pairs(pairs, 1, 0.5, match_support(pairs, glob)) == [1]


def test_support_screen_drops_the_pairs_the_whole_image_matches_deny(scene):
    from a2pm.fusion.select import support_counts, support_screen
    glob = scene.global_matches(n_good=1500, n_bad=0)[0]
    right = scene.area(GOOD_BOXES[0])[1]
    wrong = (GOOD_BOXES[0], (400.0, 300.0, 600.0, 470.0))
    empty = ((0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 1.0, 1.0))
    counts = support_counts([right, wrong, empty], glob)
    assert counts[0, 0] > 50 and counts[1, 0] < counts[1, 1] / 10 and (counts[2] == 0).all()
    assert support_screen(counts, 0.5, 3).tolist() == [True, False, False]   # no evidence: out
    assert support_screen(counts, 0.5, 0).tolist() == [True, False, True]    # 0.5 without any
    assert support_screen(counts, None, 3).all()
    assert support_screen(np.zeros((0, 3)), 0.5, 3).shape == (0,)


def test_fusion_matches_no_screened_out_pair_and_says_which_passed(kitti):
    img0, img1, _ = kitti
    glob = match_whole(SIFTMatcher(), img0, img1, 640)
    b0, b1 = KITTI_PAIRS[0]
    w = img1.shape[1]
    elsewhere = (w - (b1[2] - b1[0]) - 1, b1[1], w - 1, b1[3])     # box1 moved to the far side
    pairs = [_Scored(b0, elsewhere, 0.95), _Scored(*KITTI_PAIRS[0], 0.9), _Scored(*KITTI_PAIRS[1], 0.7)]
    matcher = CountingSIFT()
    r = AreaFusion({"max_areas": 4})(matcher, img0, img1, pairs, glob)
    assert r.screened == (1, 2) and len(matcher.batches[0]) == 2
    assert [a.score for a in r.areas] == [0.9, 0.7] and r.to_dict()["screened"] == [1, 2]
    off = AreaFusion({"max_areas": 4, "min_support": None, "select_by": "score",
                      "select_overlap": 1.0})(SIFTMatcher(), img0, img1, pairs, glob)
    assert off.screened == (0, 1, 2) and len(off.areas) == 3
    for bad in ({"min_support": 1.5}, {"min_joining": -1}, {"min_support": "high"}):
        with pytest.raises(ConfigError) as e:
            AreaFusion(bad)
        assert e.value.field == next(iter(bad))


def test_crops_are_magnified_at_most_max_zoom():
    img = np.zeros((480, 640), np.uint8)
    c = crop_area(img, (300, 200, 350, 250), size=640, max_zoom=2.0)     # 60 px window -> 120
    assert c.window[2] - c.window[0] == 60 and c.image.shape == (120, 120)
    assert c.scale == pytest.approx((0.5, 0.5))
    big = crop_area(img, (0, 0, 600, 450), size=640, max_zoom=2.0)       # no magnification: 640
    assert big.image.shape == (640, 640)
    np.testing.assert_allclose(c.to_full(c.to_crop(np.array([[310.0, 215.0]]))), [[310.0, 215.0]])


# ---------------------------------------------------------------- the crops' keypoint budget

def _crop_pair(side, size=480):
    img = np.zeros((480, 640), np.uint8)
    box = (300 - side / 2.4, 240 - side / 2.4, 300 + side / 2.4, 240 + side / 2.4)  # window: side
    c = crop_area(img, box, size=size, max_zoom=2.0)
    return c, c


def test_crop_budget_is_scaled_by_crop_pixels_for_quadratic_matchers():
    from a2pm.fusion.matching import MIN_CROP_KEYPOINTS, crop_budget
    lg = get_matcher("xfeat_lighterglue")                   # max_keypoints 4096, quadratic
    full = _crop_pair(400)                                  # 400 px window -> 480 x 480 crop
    assert full[0].image.shape == (480, 480)
    assert crop_budget(lg, *full, 480, 1.0, 1024) == 1024
    assert crop_budget(lg, *full, 480, 1.0, 2000) == 1984   # rounded to 64
    half = _crop_pair(170)                                  # 170 px window -> 340 x 340 (zoom 2)
    assert half[0].image.shape == (340, 340)
    assert crop_budget(lg, *half, 480, 1.0, 2048) == 64 * round(2048 * 340 ** 2 / 480 ** 2 / 64)
    assert crop_budget(lg, *_crop_pair(40), 480, 1.0, 1024) == MIN_CROP_KEYPOINTS  # 80 px crop
    assert crop_budget(lg, *full, 480, 1.0, None) is None   # the whole budget (SPEC 6)
    assert crop_budget(lg, *full, 480, 1.0, 8192) is None   # never more than the matcher's own
    aliked = get_matcher("aliked_lightglue")                # max_keypoints 2048
    assert crop_budget(aliked, *full, 480, 1.0, 1024) == 1024
    for name in ("xfeat_star", "xfeat", "sift"):            # not quadratic in keypoints: as they are
        assert crop_budget(get_matcher(name), *full, 480, 1.0, 1024) is None
    for bad in (0, 0.5, "half", True, -5):
        with pytest.raises(ConfigError) as e:
            AreaFusion({"crop_keypoints": bad})
        assert e.value.field == "crop_keypoints" and "crop_keypoints" in str(e.value)


def test_variant_changes_one_setting_and_shares_cache_and_device():
    from a2pm.cache import Cache
    cache = Cache()
    lg = get_matcher("xfeat_lighterglue", cache=cache)
    v = lg.variant(max_keypoints=512)
    assert v.conf["max_keypoints"] == 512 and lg.conf["max_keypoints"] == 4096
    assert v.cache is cache and v.device == lg.device and type(v) is type(lg)
    assert lg.variant(max_keypoints=512) is v and lg.variant() is lg
    assert {k: x for k, x in v.conf.items() if k != "max_keypoints"} == \
        {k: x for k, x in lg.conf.items() if k != "max_keypoints"}


def test_area_crops_are_matched_within_their_keypoint_budget(kitti):
    """A real LighterGlue on KITTI areas: with crop_keypoints 1024 each crop is extracted
    with a quarter of the 4096 keypoints, so fewer raw matches than with the whole budget,
    and the matches still follow the true epipolar geometry."""
    img0, img1, F = kitti
    lg = get_matcher("xfeat_lighterglue")
    whole = match_area_pairs_detailed(lg, img0, img1, KITTI_PAIRS[:1], conf={"crop_keypoints": None})
    cut = match_area_pairs_detailed(lg, img0, img1, KITTI_PAIRS[:1], conf={"crop_keypoints": 1024})
    variant = lg.variant(max_keypoints=1024)
    assert variant.feature_stats["extractions"] == 2 and lg.feature_stats["extractions"] == 2
    assert len(variant.extract(cut[0].crop0.image)["keypoints"]) == 1024
    assert 50 <= cut[0].n_raw <= 1024 and cut[0].n_raw < whole[0].n_raw
    m = cut[0].matches
    err = sampson_distance(F, m.points0, m.points1)
    assert len(m) >= 50 and np.median(err) < 2.0
