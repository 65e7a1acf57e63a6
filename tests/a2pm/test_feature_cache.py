"""Per-image features of the sparse matchers and XFeat*, cached by content: the same matches as
without the cache, N pairs over M images cost M extractions, and a pair matched again costs
no match."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.image_io import read_image, resize_longer
from a2pm.pipeline import Pipeline
from a2pm.point_matchers import get_matcher


@pytest.fixture(scope="module")
def images(data_dir):
    root = data_dir / "sfm" / "fountain-P11" / "images"
    return [resize_longer(read_image(root / f"000{i}.jpg"), 320)[0] for i in range(3)]


@pytest.mark.parametrize("name", ["sift", "xfeat", "xfeat_star", "xfeat_lighterglue",
                                  "aliked_lightglue"])
def test_cached_features_give_the_same_matches(name, images, tmp_path):
    conf = {"max_keypoints": 512}
    plain = get_matcher(name, conf, device="cpu")
    cached = get_matcher(name, conf, device="cpu", cache=Cache(tmp_path))
    assert cached.per_image_features
    pairs = list(combinations(range(3), 2)) * 2  # every pair twice
    for i, j in pairs:
        a, b = plain.match(images[i], images[j]), cached.match(images[i], images[j])
        assert len(a) > 20
        assert np.array_equal(a.points0, b.points0) and np.array_equal(a.points1, b.points1)
        assert np.allclose(a.confidence, b.confidence)
    # 3 pairs over 3 images, each twice: 3 extractions (one per image), every other feature
    # lookup of the first round a hit, and the second round answered by the pairs' matches
    assert cached.feature_stats == {"extractions": 3, "hits": 3, "pair_hits": 3}
    assert plain.feature_stats["extractions"] == 2 * len(pairs)
    # a new matcher on the same store: nothing extracted or matched again
    again = get_matcher(name, conf, device="cpu", cache=Cache(tmp_path))
    again.match(images[0], images[1])
    assert again.feature_stats == {"extractions": 0, "hits": 0, "pair_hits": 1}
    # the other order is another pair (its matches are matched anew, from cached features)
    swapped = again.match(images[1], images[0])
    assert again.feature_stats == {"extractions": 0, "hits": 2, "pair_hits": 1}
    assert len(swapped) > 20
    # another conf is another question: its features and matches are its own
    other = get_matcher(name, {"max_keypoints": 256}, device="cpu", cache=Cache(tmp_path))
    other.match(images[0], images[1])
    assert other.feature_stats == {"extractions": 2, "hits": 0, "pair_hits": 0}


def test_prepare_puts_the_default_matchers_features_in_the_cache(images, tmp_path):
    pipe = Pipeline({"matcher": "xfeat_lighterglue", "size": 320}, device="cpu",
                    cache=Cache(tmp_path))
    assert pipe.prepare(images[0], "none") == {"features": False}
    assert pipe.prepare(images[0], "none") == {"features": True}
    pipe.prepare(images[1], "none")
    pm = pipe._part("matcher", "xfeat_lighterglue", None)
    before = dict(pm.feature_stats)
    r = pipe.match(images[0], images[1], area="none")
    assert len(r.matches) > 20
    assert pm.feature_stats["extractions"] == before["extractions"]  # both from the cache
    # found twice each: by the match's per-image step (a2pm.parallel), then by the match
    assert pm.feature_stats["hits"] == before["hits"] + 4
    # the same pair again: its matches from the cache, the features only looked up by the
    # per-image step
    again = pipe.match(images[0], images[1], area="none")
    assert np.array_equal(again.matches.points0, r.matches.points0)
    assert pm.feature_stats["pair_hits"] == before["pair_hits"] + 1
    assert pm.feature_stats["hits"] == before["hits"] + 6
    # XFeat*'s per-image features too (the default matcher's whole-image match of a warm pair)
    star = Pipeline({"matcher": "xfeat_star", "size": 320}, device="cpu", cache=Cache(tmp_path))
    assert star.prepare(images[0], "none") == {"features": False}
    assert star.prepare(images[0], "none") == {"features": True}


def test_xfeat_star_batched_crops_match_the_per_image_path(images):
    """Without a cache XFeat* runs same-shape pairs as one network batch; the matches are
    those of the per-image path within float rounding."""
    star = get_matcher("xfeat_star", {"max_keypoints": 1024}, device="cpu")
    pairs = [(images[0], images[1]), (images[1], images[2])]
    for one, batched in zip([star.match(a, b) for a, b in pairs], star.match_batch(pairs)):
        assert len(one) > 20 and len(one) == len(batched)
        assert np.abs(one.points0 - batched.points0).max() < 1e-3
        assert np.abs(one.points1 - batched.points1).max() < 1e-3
