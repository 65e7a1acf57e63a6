"""DMESA's patch_features: ALIKED's dense descriptors as the source of patch matches."""

from __future__ import annotations

import numpy as np
import pytest

from a2pm.area_graph import AreaGraph
from a2pm.area_matchers import DMESA, get_area_matcher
from a2pm.area_matchers.coarse import CoarseMatcher
from a2pm.area_matchers.patch_sources import AlikedPatches, patch_source
from a2pm.errors import ConfigError
from a2pm.eval.area_truth import AreaTruth
from a2pm.eval.datasets import load_set
from a2pm.image_io import read_image

import cv2


@pytest.fixture(scope="module")
def pair(data_dir):
    """rgbd_1_2 (depth on both sides, known pose): its images and the eval's ground truth."""
    p = next(p for p in load_set(data_dir / "rgbd").pairs if p.id == "rgbd_1_2")
    im0, im1 = read_image(p.image0), read_image(p.image1)
    depth0 = cv2.imread(str(p.depth0), cv2.IMREAD_UNCHANGED)
    return im0, im1, AreaTruth.load(p, im0.shape, im1.shape, depth0)


@pytest.fixture(scope="module")
def aliked_dmesa():
    return DMESA({"patch_features": "aliked"}, device="cpu")


#: the share of DMESA's proposals on rgbd_1_2's grid of areas that the eval's ground truth
#: judges right, per source, at least: aliked 11 of 15, aliked_lightglue 13 of 15 (XFeat's
#: patches: 20 of 29, 0.69)
RIGHT = {"aliked": 0.7, "aliked_lightglue": 0.8}


def grid_graph(size=(640, 480), side=200, step=(110, 140)):
    w, h = size
    boxes = [(x, y, x + side, y + side) for x in range(0, w - side + 1, step[0])
             for y in range(0, h - side + 1, step[1])]
    return AreaGraph.build(boxes, image_size=size)


def test_aliked_dense_map_is_one_unit_descriptor_per_patch(aliked_dmesa, pair):
    im0 = pair[0]
    feats = aliked_dmesa.coarse.image_features(im0)
    assert isinstance(aliked_dmesa.coarse, AlikedPatches)
    assert feats.working_size == (640, 480) and feats.grid_shape == (60, 80)
    assert feats.descriptors.shape[2] == 128
    norms = np.linalg.norm(feats.descriptors.astype(np.float32), axis=2)
    np.testing.assert_allclose(norms, 1.0, atol=2e-3)


@pytest.mark.parametrize("source", sorted(RIGHT))
def test_aliked_patch_matches_give_areas_right_by_the_ground_truth(source, aliked_dmesa, pair):
    """Every proposal on a pair with depth and pose is judged as the eval judges it
    (a2pm.eval.area_truth: most of each box lands in the other by depth and pose)."""
    im0, im1, truth = pair
    graph = grid_graph()
    dmesa = aliked_dmesa if source == "aliked" else DMESA({"patch_features": source}, "cpu")
    out = dmesa.match_areas(im0, im1, graph, graph)
    assert {m.direction for m in out} == {"0to1", "1to0"}
    verdicts = [truth.is_right(m.box0, m.box1) for m in out]
    judged = [v for v in verdicts if v is not None]
    assert len(judged) >= 10
    assert sum(judged) / len(judged) >= RIGHT[source]
    for m in out:
        assert 0 <= m.score <= 1
        assert all(0 <= v <= lim for v, lim in zip(m.box0 + m.box1, (640, 480) * 4))


def test_aliked_and_xfeat_products_do_not_share_cache_entries(pair, tmp_path):
    from a2pm.cache import Cache
    cache = Cache(tmp_path)
    im0 = pair[0]
    xfeat = CoarseMatcher(device="cpu", cache=cache).image_features(im0)
    aliked = AlikedPatches(device="cpu", cache=cache).image_features(im0)
    assert xfeat.descriptors.shape[2] == 64 and aliked.descriptors.shape[2] == 128


@pytest.mark.parametrize("value", ["sift", "ALIKED", None, 3])
def test_unknown_patch_features_is_a_config_error_naming_the_field(value):
    with pytest.raises(ConfigError) as err:
        get_area_matcher("dmesa", {"patch_features": value}, device="cpu")
    assert err.value.field == "patch_features"
    if isinstance(value, str):  # another type is refused by the conf's type check first
        assert all(name in err.value.message for name in ("xfeat", "aliked", "aliked_lightglue"))
    with pytest.raises(ConfigError):
        patch_source(value)


def test_default_patch_features_are_xfeat():
    assert DMESA.default_conf["patch_features"] == "xfeat"
    assert patch_source("xfeat") is CoarseMatcher
