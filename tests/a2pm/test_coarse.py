"""Coarse patch matching: frames, dual-softmax MNN, real-image translations, the cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from a2pm.area_matchers import coarse as coarse_module
from a2pm.area_matchers.coarse import (CoarseMatcher, mutual_dual_softmax, points_in_box,
                                       square_crops, working_size)
from a2pm.cache import Cache
from a2pm.errors import ConfigError, InputError
from a2pm.image_io import read_image


@pytest.fixture(scope="module")
def image(data_dir):
    return read_image(data_dir / "rgbd" / "color" / "1.png")


@pytest.fixture(scope="module")
def coarse():
    return CoarseMatcher(device="cpu")


def shifted(image, dx, dy):
    """The image translated by (dx, dy) px, uncovered pixels black."""
    out = np.zeros_like(image)
    out[dy:, dx:] = image[:image.shape[0] - dy, :image.shape[1] - dx]
    return out


# ------------------------------------------------------------------ frames and crops

def test_working_size_keeps_aspect_in_multiples_of_32():
    assert working_size(640, 480, 640) == (640, 480)
    assert working_size(1241, 376, 640) == (640, 192)
    assert working_size(100, 50, 640) == (640, 320)
    assert working_size(20, 1000, 640) == (32, 640)


def test_square_crops_fit_inside_and_map_back_exactly():
    gray = np.arange(480 * 640, dtype=np.float32).reshape(480, 640)
    # An 80x100 box at the right edge: its 100 px square is moved left to fit.
    crops, tr = square_crops(gray, np.array([[560.0, 10, 640, 110]]), 100)
    x0, y0, k = tr[0]
    assert (x0, y0, k) == (540, 10, 1.0)
    np.testing.assert_array_equal(crops[0], gray[10:110, 540:640])
    # Downscaled by 2: crop edge u maps to original edge x0 + 2 u.
    crops, tr = square_crops(gray, np.array([[100.0, 100, 300, 300]]), 100)
    assert tuple(tr[0]) == (100, 100, 2.0)
    np.testing.assert_allclose(crops[0], gray[100:300, 100:300].reshape(100, 2, 100, 2)
                               .mean(axis=(1, 3)), rtol=1e-5)


def test_square_crop_of_an_area_wider_than_the_image_is_padded():
    gray = np.random.default_rng(0).random((100, 400), dtype=np.float32)
    crops, tr = square_crops(gray, np.array([[0.0, 10, 300, 90]]), 150)
    x0, y0, k = tr[0]
    assert (x0, y0, k) == (0, -100, 2.0)  # 300 px square centred on the 100 px tall image
    assert crops.shape == (1, 150, 150)
    # The image occupies crop rows 50..100; above and below replicate its border rows.
    assert np.ptp(crops[0, :50], axis=0).max() < 1e-6
    assert np.ptp(crops[0, 100:], axis=0).max() < 1e-6
    assert np.ptp(crops[0, 50:100], axis=0).max() > 0.1


# ------------------------------------------------------------------ dual softmax

def brute_force(a, b, temperature):
    s = a @ b.transpose(1, 2) / temperature
    p = s.softmax(2) * s.softmax(1)
    rows, cols = p.argmax(2), p.argmax(1)
    mutual = torch.gather(cols, 1, rows) == torch.arange(a.shape[1])
    return rows, torch.where(mutual, p.amax(2), 0.0)


@pytest.mark.parametrize("max_elements", [2 ** 25, 50_000])  # one block / row blocks
@pytest.mark.parametrize("temperature", [0.02, 0.1])
def test_mutual_dual_softmax_equals_the_brute_force_definition(max_elements, temperature):
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(3, 200, 64, generator=g), dim=2)
    b = F.normalize(torch.randn(1, 700, 64, generator=g), dim=2)
    b[0, :200] = F.normalize(a[0] + 0.05 * torch.randn(200, 64, generator=g), dim=1)
    best, conf = mutual_dual_softmax(a, b, temperature, max_elements)
    ref_best, ref_conf = brute_force(a, b.expand(3, -1, -1), temperature)
    assert torch.equal(best, ref_best)
    torch.testing.assert_close(conf, ref_conf, atol=2e-5, rtol=1e-3)
    planted = (best[0] == torch.arange(200)) & (conf[0] > 0)
    assert planted.float().mean() > 0.95  # the planted correspondences are found


def test_the_cpu_path_equals_the_batched_path_bit_for_bit():
    # On a CPU the items go one at a time (cache-sized, numpy's argmax); a GPU runs the
    # batched block: the same arithmetic, so the same bits.
    g = torch.Generator().manual_seed(1)
    a = F.normalize(torch.randn(5, 144, 64, generator=g), dim=2)
    b = F.normalize(torch.randn(1, 900, 64, generator=g), dim=2)
    b[0, :144] = F.normalize(a[2] + 0.05 * torch.randn(144, 64, generator=g), dim=1)
    for target in (b, b.expand(5, -1, -1).contiguous()):  # shared, and one per item
        got = coarse_module._dual_softmax_items_cpu(a, target, 50.0)
        ref = coarse_module._dual_softmax_block(a, target, 50.0)
        for x, y in zip(got, ref):
            assert torch.equal(x, y)
    assert (got[2] & (got[0][2] == torch.arange(144))).float().mean() > 0.95


def test_an_item_too_large_for_the_cache_goes_in_row_blocks(monkeypatch):
    # an image against an image: rows in blocks, each computed twice; the matches are the
    # batched path's, the confidences within float rounding (column sums in another order)
    g = torch.Generator().manual_seed(2)
    a = F.normalize(torch.randn(1, 1000, 64, generator=g), dim=2)
    b = F.normalize(torch.randn(1, 1200, 64, generator=g), dim=2)
    b[0, :1000] = F.normalize(a[0] + 0.2 * torch.randn(1000, 64, generator=g), dim=1)
    ref = coarse_module._dual_softmax_block(a, b, 10.0)
    whole = coarse_module._dual_softmax_items_cpu(a, b, 10.0)
    monkeypatch.setattr(coarse_module, "_CPU_RESIDENT", 1000 * 1200 - 1)
    monkeypatch.setattr(coarse_module, "_CPU_BLOCK_ROWS", 96)  # 11 blocks, the last one short
    blocks, item = [], coarse_module._item_cpu

    def spy(a1, b1t, buf, block):
        blocks.append(block)
        return item(a1, b1t, buf, block)
    monkeypatch.setattr(coarse_module, "_item_cpu", spy)
    blocked = coarse_module._dual_softmax_items_cpu(a, b, 10.0)
    assert blocks == [96]
    assert all(torch.equal(x, y) for x, y in zip(whole, ref))
    assert torch.equal(blocked[0], ref[0]) and torch.equal(blocked[2], ref[2])
    torch.testing.assert_close(blocked[1], ref[1], atol=1e-6, rtol=1e-5)
    assert float(ref[1][ref[2]].median()) < 0.5  # not saturated at 1: they could differ
    assert (blocked[2][0] & (blocked[0][0][:1000] == torch.arange(1000))).float().mean() > 0.85


def test_identical_descriptors_give_one_match_per_column_at_most():
    a = torch.ones(1, 50, 8) / np.sqrt(8)
    best, conf = mutual_dual_softmax(a, a.clone(), 0.02)
    assert (conf > 0).sum() == 1 and conf.max() == pytest.approx(1 / 2500, rel=1e-4)


# ------------------------------------------------------------------ real images

def test_image_matching_recovers_a_translation(coarse, image):
    target = shifted(image, 37, 21)
    m = coarse.match_images(coarse.image_features(image), coarse.image_features(target))
    assert len(m) > 500
    d = m.points1 - m.points0
    # Both sides are 8 px patch grids: displacements are multiples of 8 (half a patch off).
    np.testing.assert_allclose(np.median(d, axis=0), [37, 21], atol=4.0)
    assert np.mean(np.linalg.norm(d - [37, 21], axis=1) <= 6) > 0.7
    assert m.confidence.min() >= coarse.conf["min_confidence"]


def test_area_to_image_recovers_a_translation_and_stays_in_the_area(coarse, image):
    target = shifted(image, 37, 21)
    boxes = np.array([[100.0, 120, 300, 320], [300, 40, 460, 300]])
    out = coarse.match_areas_to_image(image, boxes, coarse.image_features(target))
    assert len(out) == 2
    for box, m in zip(boxes, out):
        assert len(m) > 60
        assert points_in_box(m.points0, box).all()
        d = m.points1 - m.points0
        np.testing.assert_allclose(np.median(d, axis=0), [37, 21], atol=3.0)
        assert np.mean(np.linalg.norm(d - [37, 21], axis=1) <= 8) > 0.7


def test_image_to_area_lands_inside_the_area(coarse, image):
    target = shifted(image, 37, 21)
    box = np.array([100.0, 120, 300, 320])
    f0, f1 = coarse.image_features(image), coarse.image_features(target)
    (m,) = coarse.match_image_to_areas(f1, f0, box[None])
    assert len(m) > 100 and points_in_box(m.points1, box).all()
    np.testing.assert_allclose(np.median(m.points0 - m.points1, axis=0), [37, 21], atol=4.0)


def test_matching_a_cropped_zoomed_copy_reports_original_pixels(coarse, image):
    crop = np.ascontiguousarray(image[60:420, 80:560])  # 480x360, resized to 640x480 inside
    f1 = coarse.image_features(crop)
    assert f1.working_size == (640, 480) and f1.image_size == (480, 360)
    m = coarse.match_images(coarse.image_features(image), f1)
    assert len(m) > 300
    np.testing.assert_allclose(np.median(m.points1 - m.points0, axis=0), [-80, -60], atol=3.0)


def test_a_blank_target_gives_no_confident_matches(coarse, image):
    blank = np.full_like(image, 128)
    out = coarse.match_areas_to_image(image, np.array([[100.0, 100, 300, 300]]),
                                      coarse.image_features(blank))
    assert len(out[0]) == 0
    assert len(coarse.match_images(coarse.image_features(image),
                                   coarse.image_features(blank))) == 0


def test_no_boxes_no_work(coarse, image):
    assert coarse.match_areas_to_image(image, np.zeros((0, 4)),
                                       coarse.image_features(image)) == []


# ------------------------------------------------------------------ cache and settings

def test_dense_features_are_cached_by_content_and_settings(tmp_path, image):
    cache = Cache(tmp_path / "cache")
    matcher = CoarseMatcher(device="cpu", cache=cache)
    first = matcher.image_features(image)
    assert cache.stats()["computes"] == 1
    again = CoarseMatcher(device="cpu", cache=cache).image_features(image.copy())
    assert cache.stats()["computes"] == 1
    np.testing.assert_array_equal(first.descriptors, again.descriptors)
    assert first.descriptors.shape == (60, 80, 64) and first.descriptors.dtype == np.float16
    smaller = CoarseMatcher({"image_size": 320}, device="cpu", cache=cache).image_features(image)
    assert cache.stats()["computes"] == 2 and smaller.descriptors.shape == (32, 40, 64)  # 320x256
    cache.close()


@pytest.mark.parametrize("conf", [{"crop_size": 100}, {"image_size": 0}, {"temperature": 0.0},
                                  {"min_confidence": 1.5}, {"no_such_key": 1}])
def test_bad_settings_are_config_errors(conf):
    with pytest.raises(ConfigError):
        CoarseMatcher(conf, device="cpu")


def test_bad_boxes_are_input_errors(coarse, image):
    with pytest.raises(InputError):
        coarse.crop_features(image, np.array([[0.0, 0, np.nan, 10]]))
