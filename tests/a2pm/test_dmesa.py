"""DMESA: the GMM / EM / area rule on synthetic patch matches, then real image pairs."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from a2pm.area_graph import AreaGraph
from a2pm.area_matchers import (AREA_MATCHERS, DMESA, AreaMatch, NoneAreaMatcher,
                                get_area_matcher)
from a2pm.area_matchers.dmesa import box_iou
from a2pm.area_matchers.gmm import (Mixtures, density_grid, em_diagonal, largest_component_box,
                                    pack, sample_observations)
from a2pm.errors import ConfigError, InputError
from a2pm.image_io import read_image

T_C = math.exp(-1) / (2 * math.pi)
FRAME = (640, 480)


def grid_points(box, step=8.0):
    """Patch centres of an 8 px grid inside ``box`` (edge coordinates)."""
    xs = np.arange(box[0] + step / 2, box[2], step)
    ys = np.arange(box[1] + step / 2, box[3], step)
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def mixture(points, conf):
    return Mixtures.from_points([points], [8.0 / np.asarray(conf)])


def observations(points, conf, seed=0):
    obs = sample_observations(points, 8.0 / np.asarray(conf), 32, np.random.default_rng(seed))
    samples, mask = pack([obs], (32, 2))
    return torch.from_numpy(samples), torch.from_numpy(mask)


def area_of(mix):
    dens = density_grid(mix, FRAME, 4).numpy()[0]
    return largest_component_box(dens, T_C, 4)


# ------------------------------------------------------------------ GMM / EM / area rule

def test_em_recovers_a_translated_box():
    rng = np.random.default_rng(1)
    src = (100.0, 80.0, 260.0, 200.0)
    t = np.array([53.0, 37.0])
    true = grid_points(src) + t
    fwd = np.concatenate([true + rng.normal(0, 1.5, true.shape),
                          rng.uniform([0, 0], FRAME, (12, 2))])  # 10 % wrong forward matches
    conf = rng.uniform(0.3, 0.9, len(fwd))
    rev = grid_points(src)[::2] + t + rng.normal(0, 1.5, (len(true[::2]), 2))
    samples, mask = observations(rev, np.full(len(rev), 0.5))
    mix = em_diagonal(mixture(fwd, conf), samples, mask, steps=3)
    (box, mass) = area_of(mix)
    expected = np.array(src) + np.tile(t, 2)
    np.testing.assert_allclose(box, expected, atol=8.0)
    assert mass > 0.9
    # The wrong forward matches got no support from the reverse matches.
    assert mix.weights[0, len(true):].sum() < 0.01


def test_em_cycle_consistency_removes_a_larger_spurious_cluster():
    true_box, spurious_box = (60.0, 60.0, 140.0, 140.0), (400.0, 250.0, 504.0, 354.0)
    fwd = np.concatenate([grid_points(true_box), grid_points(spurious_box)])
    conf = np.full(len(fwd), 0.5)
    samples, mask = observations(grid_points(true_box), np.full(100, 0.5))
    before, _ = area_of(mixture(fwd, conf))  # the forward GMM alone picks the bigger cluster
    assert box_iou([before], [spurious_box])[0, 0] > 0.7
    after, _ = area_of(em_diagonal(mixture(fwd, conf), samples, mask, steps=3))
    assert box_iou([after], [true_box])[0, 0] > 0.7


def test_largest_component_drops_a_stray_far_away_match():
    cluster = grid_points((200.0, 150.0, 300.0, 250.0))
    pts = np.concatenate([cluster, [[600.0, 40.0]]])
    conf = np.concatenate([np.full(len(cluster), 0.4), [0.95]])
    dens = density_grid(mixture(pts, conf), FRAME, 4).numpy()[0]
    above = dens / dens.max() >= T_C
    assert above[40 // 4, 600 // 4]  # the stray patch is above threshold on its own ...
    box, mass = largest_component_box(dens, T_C, 4)
    assert box[2] < 320 and box[1] > 130  # ... but not in the box
    np.testing.assert_allclose(box, (200, 150, 300, 250), atol=10)
    assert 0.9 < mass < 1.0


def test_neighbour_restricted_em_equals_full_em_when_all_components_are_neighbours():
    rng = np.random.default_rng(3)
    mu0 = rng.uniform(0, 100, (20, 2))
    var0 = rng.uniform(4, 30, 20)
    obs = rng.uniform(0, 100, (30, 2))
    samples, mask = observations(obs, np.full(30, 0.3), seed=5)
    got = em_diagonal(mixture(mu0, 8.0 / var0), samples, mask, steps=3, neighbours=20)
    # Reference: textbook EM for a diagonal GMM, every sample against every component.
    x = samples[0].reshape(-1, 2).numpy()
    mu, var, pi = mu0.copy(), np.repeat(var0[:, None], 2, axis=1), np.full(20, 1 / 20)
    for _ in range(3):
        logp = (np.log(pi) - 0.5 * (((x[:, None] - mu) ** 2) / var
                                    + np.log(2 * np.pi * var)).sum(2))
        r = np.exp(logp - logp.max(1, keepdims=True))
        r /= r.sum(1, keepdims=True)
        nk = r.sum(0)
        mu = r.T @ x / nk[:, None]
        var = np.maximum(r.T @ (x * x) / nk[:, None] - mu ** 2, 1.0)
        pi = nk / len(x)
    np.testing.assert_allclose(got.means[0].numpy(), mu, atol=1e-3)
    np.testing.assert_allclose(got.variances[0].numpy(), var, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(got.weights[0].numpy(), pi, atol=1e-5)


def test_em_of_a_batch_of_uneven_areas_equals_each_area_alone():
    # The areas of an image have very different numbers of reverse matches (none, a
    # few, many): EM packs only the real ones into one list, and sums each back into its
    # own area's mixture; in chunks or not, the result is each area's own EM.
    rng = np.random.default_rng(7)
    means = [rng.uniform(0, 200, (k, 2)) for k in (30, 12, 25, 40)]
    confs = [rng.uniform(0.2, 0.9, len(m)) for m in means]
    revs = [rng.uniform(0, 200, (k, 2)) for k in (60, 0, 5, 33)]
    obs = [sample_observations(r, np.full(len(r), 16.0), 32, np.random.default_rng(i))
           for i, r in enumerate(revs)]
    samples, mask = (torch.from_numpy(x) for x in pack(obs, (32, 2)))
    batch = Mixtures.from_points(means, [8.0 / c for c in confs])
    together = em_diagonal(batch, samples, mask, steps=3)
    chunked = em_diagonal(batch, samples, mask, steps=3, max_elements=32 * 16 * 7)
    for i, (m, c) in enumerate(zip(means, confs)):
        s_i, m_i = (torch.from_numpy(x) for x in pack([obs[i]], (32, 2)))
        alone = em_diagonal(mixture(m, c), s_i, m_i, steps=3)
        k = len(m)
        for got in (together, chunked):
            torch.testing.assert_close(got.means[i, :k], alone.means[0], rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(got.variances[i, :k], alone.variances[0], rtol=1e-9,
                                       atol=1e-9)
            torch.testing.assert_close(got.weights[i, :k], alone.weights[0], rtol=1e-9,
                                       atol=1e-12)
            assert not got.weights[i, k:].any()  # padding stays dead
    assert torch.equal(together.means[1], batch.means[1])  # no observations: unchanged
    assert not torch.equal(together.means[0], batch.means[0])


def test_separable_density_equals_direct_evaluation():
    rng = np.random.default_rng(4)
    mix = Mixtures(torch.from_numpy(rng.uniform(0, 64, (2, 5, 2))),
                   torch.from_numpy(rng.uniform(2, 40, (2, 5, 2))),
                   torch.from_numpy(np.full((2, 5), 0.2)))
    dens = density_grid(mix, (64, 48), 4).numpy()
    gx, gy = np.meshgrid(np.arange(16) * 4 + 2.0, np.arange(12) * 4 + 2.0)
    for n in range(2):
        m, v = mix.means[n].numpy(), mix.variances[n].numpy()
        ref = sum(0.2 * np.exp(-0.5 * ((gx - m[k, 0]) ** 2 / v[k, 0] + (gy - m[k, 1]) ** 2
                                       / v[k, 1])) / (2 * np.pi * np.sqrt(v[k].prod()))
                  for k in range(5))
        np.testing.assert_allclose(dens[n], ref, rtol=1e-5, atol=1e-9)


def test_a_mixture_without_observations_is_left_as_it_is():
    mix = mixture(grid_points((0.0, 0.0, 40.0, 40.0)), np.full(25, 0.5))
    samples, mask = pack([np.zeros((0, 32, 2))], (32, 2))
    out = em_diagonal(mix, torch.from_numpy(samples), torch.from_numpy(mask), steps=3)
    assert torch.equal(out.means, mix.means) and torch.equal(out.weights, mix.weights)
    assert largest_component_box(np.zeros((4, 4)), T_C, 4) is None


# ------------------------------------------------------------------ real pairs

@pytest.fixture(scope="module")
def dmesa():
    return DMESA(device="cpu")


@pytest.fixture(scope="module")
def rgbd(data_dir):
    rows = [json.loads(line) for line in (data_dir / "rgbd" / "pairs.jsonl").read_text()
            .splitlines() if line.strip()]
    row = next(r for r in rows if r["id"] == "rgbd_1_2")
    base = data_dir / "rgbd"
    depth = cv2.imread(str(base / row["depth0"]), cv2.IMREAD_UNCHANGED) / row["depth_scale"]
    return (read_image(base / row["image0"]), read_image(base / row["image1"]), depth,
            np.array(row["K0"]), np.array(row["K1"]), np.array(row["T_0to1"]))


def grid_graph(size=(640, 480), side=200, step=(110, 140)):
    w, h = size
    boxes = [(x, y, x + side, y + side) for x in range(0, w - side + 1, step[0])
             for y in range(0, h - side + 1, step[1])]
    return AreaGraph.build(boxes, image_size=size)


def reproject(point, depth, k0, k1, t01):
    x, y = int(point[0]), int(point[1])
    win = depth[max(0, y - 5):y + 6, max(0, x - 5):x + 6]
    if not (win > 0).any():
        return None
    ray = np.linalg.inv(k0) @ np.array([point[0], point[1], 1.0]) * np.median(win[win > 0])
    p = k1 @ (t01[:3, :3] @ ray + t01[:3, 3])
    return p[:2] / p[2]


def test_dmesa_areas_contain_the_ground_truth_reprojection(dmesa, rgbd):
    im0, im1, depth, k0, k1, t01 = rgbd
    graph = grid_graph()
    assert len(graph.nodes_at_level(1)) == 15
    timings = {}
    out = dmesa.match_areas(im0, im1, graph, graph, timings=timings)
    assert {"features", "image_matching", "patch_matching", "em", "areas", "total"} <= set(timings)
    assert {m.direction for m in out} == {"0to1", "1to0"}
    checked = contained = 0
    for m in out:
        assert all(0 <= v <= lim for v, lim in zip(m.box0, (640, 480) * 2))
        assert 0 <= m.score <= 1
        # A box covering most of the image would contain anything: areas stay areas.
        assert (m.box1[2] - m.box1[0]) * (m.box1[3] - m.box1[1]) < 0.4 * 640 * 480
        if m.direction != "0to1":
            continue
        p = reproject(((m.box0[0] + m.box0[2]) / 2, (m.box0[1] + m.box0[3]) / 2),
                      depth, k0, k1, t01)
        if p is None or not (0 <= p[0] < 640 and 0 <= p[1] < 480):
            continue  # not visible in image 1
        checked += 1
        contained += m.box1[0] <= p[0] < m.box1[2] and m.box1[1] <= p[1] < m.box1[3]
    assert checked >= 6
    assert contained / checked >= 0.85


def test_cached_area_crops_give_the_same_areas(dmesa, rgbd, tmp_path):
    """An image's area crops are a per-image product: with a cache, the second pair the
    image is in takes them from it, and the areas are those computed without a cache."""
    from a2pm.cache import Cache
    im0, im1, *_ = rgbd
    graph = grid_graph()
    cached = DMESA(device="cpu", cache=Cache(tmp_path))
    calls = []
    compute = cached.coarse.crop_features
    cached.coarse.crop_features = lambda *a, **k: calls.append(len(a[1])) or compute(*a, **k)
    for a, b in ((im0, im1), (im0, im1[::-1, ::-1].copy())):
        want = [(m.box0, m.box1, m.score) for m in dmesa.match_areas(a, b, graph, graph)]
        got = [(m.box0, m.box1, m.score) for m in cached.match_areas(a, b, graph, graph)]
        assert got == want and want
    # image 0's 15 crops once, then each image 1's (all of its areas, a subset used)
    assert calls == [15, 15, 15]


def test_identical_images_match_each_area_to_itself(dmesa, rgbd):
    im0 = rgbd[0]
    graph = grid_graph(step=(220, 280))
    sources = [n.box for n in graph.nodes_at_level(1)]
    out = dmesa.match_areas(im0, im0.copy(), graph, graph)
    assert len(out) == len(sources)  # image 1's areas are all covered: no "1to0" pass
    for m in out:
        assert m.direction == "0to1"
        assert box_iou([m.box0], [m.box1])[0, 0] > 0.85
        assert box_iou([m.box0], sources)[0].max() > 0.7
        assert m.score > 0.8
    again = dmesa.match_areas(im0, im0.copy(), graph, graph)
    assert again == out  # seeded: deterministic


def test_no_source_areas_gives_no_matches(dmesa, rgbd):
    im0, im1 = rgbd[:2]
    empty = AreaGraph.build(np.zeros((0, 4)), image_size=(640, 480))
    assert empty.nodes_at_level(1) == ()
    assert dmesa.match_areas(im0, im1, empty, empty) == []


def test_areas_matching_nothing_give_no_matches(dmesa, rgbd):
    im0 = rgbd[0]
    graph = grid_graph(step=(220, 280))
    blank = np.full_like(im0, 128)
    assert dmesa.match_areas(im0, blank, graph, graph) == []
    assert dmesa.match_areas(blank, blank, graph, graph) == []


def test_a_graph_of_another_image_size_is_an_input_error(dmesa, rgbd):
    im0, im1 = rgbd[:2]
    with pytest.raises(InputError) as err:
        dmesa.match_areas(im0, im1, grid_graph((1241, 376), side=150, step=(300, 200)),
                          grid_graph())
    assert err.value.field == "graph0"
    with pytest.raises(InputError):
        dmesa.match_areas(im0, im1, None, grid_graph())


# ------------------------------------------------------------------ registry and types

def test_registry_builds_by_name_and_lists_the_allowed_names(rgbd):
    assert set(AREA_MATCHERS) == {"dmesa", "mesa", "none"}
    assert isinstance(get_area_matcher("dmesa", {"em_steps": 1}, device="cpu"), DMESA)
    with pytest.raises(ConfigError) as err:
        get_area_matcher("mesa2")
    assert "dmesa" in err.value.message and "none" in err.value.message
    with pytest.raises(ConfigError):
        get_area_matcher("dmesa", {"em_stepz": 1})
    with pytest.raises(ConfigError):
        get_area_matcher("dmesa", {"grid_stride": 3})


def test_none_matcher_returns_no_areas_without_graphs(rgbd):
    none = get_area_matcher("none", device="cpu")
    assert isinstance(none, NoneAreaMatcher) and not none.needs_graphs
    assert none.match_areas(rgbd[0], rgbd[1], None, None) == []


def test_area_match_validates_its_fields():
    m = AreaMatch((0, 0, 10, 10), [5, 5, 20, 20], 0.5, "0to1")
    assert m.box1 == (5.0, 5.0, 20.0, 20.0) and m.to_dict()["direction"] == "0to1"
    for kwargs in ({"box0": (0, 0, 0, 10)}, {"score": 1.5}, {"direction": "both"},
                   {"box1": (0, 0, float("nan"), 1)}):
        args = {"box0": (0, 0, 10, 10), "box1": (0, 0, 10, 10), "score": 0.5,
                "direction": "1to0", **kwargs}
        with pytest.raises(InputError):
            AreaMatch(**args)


def test_min_area_level_grows_small_and_thin_boxes_to_the_level_size():
    from a2pm.area_matchers.base import AreaMatch
    from a2pm.area_matchers.dmesa import DMESA
    d = DMESA({"min_area_level": 1})
    m = AreaMatch((100, 100, 120, 114), (10, 20, 300, 30), 0.5, "0to1")
    g = d._grown(m, (360, 540), (360, 540))
    for box, orig in ((g.box0, m.box0), (g.box1, m.box1)):
        w, h = (box[2] - box[0]) * 640 / 540, (box[3] - box[1]) * 480 / 360   # graph frame
        assert w * h >= 130 ** 2 - 1e-6 and max(w / h, h / w) <= 4 + 1e-9
        assert box[0] <= orig[0] and box[1] <= orig[1] and box[2] >= orig[2] and box[3] >= orig[3]
        assert 0 <= box[0] and 0 <= box[1] and box[2] <= 540 and box[3] <= 360
    assert g.score == m.score and g.direction == m.direction
    assert DMESA()._grown(m, (360, 540), (360, 540)) is m                    # off by default
    with pytest.raises(ConfigError):
        DMESA({"min_area_level": 9})
