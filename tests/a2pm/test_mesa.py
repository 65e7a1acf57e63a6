"""MESA: the min cut against brute force, ABN pruning, the global energy on hand-built
graphs, then real pairs (rgbd with its depth ground truth) and bad input."""

from __future__ import annotations

import itertools
import json

import cv2
import numpy as np
import pytest

from a2pm.area_graph import AreaGraph
from a2pm.area_graph.graph import Node
from a2pm.area_matchers import MESA, get_area_matcher
from a2pm.area_matchers.amrf import amrf_energy, min_cut_labels, resolve_solver
from a2pm.area_matchers.energy import (fuse_boxes, global_energy, relation_pairs,
                                       select_candidates)
from a2pm.area_matchers.similarity import SimilarityMatrix, inclusion_depths
from a2pm.cache import Cache
from a2pm.errors import ConfigError
from a2pm.eval.metrics import _reprojected_box, box_iou
from a2pm.eval.datasets import load_set
from a2pm.geometry import pose_error_deg
from a2pm.image_io import read_image
from a2pm.pipeline import Pipeline

SOLVERS = ["builtin", "pymaxflow"]


# ------------------------------------------------------------------ min cut

def brute_force(sims, edges, weights, lam):
    best = None
    for bits in itertools.product((0, 1), repeat=len(sims)):
        e = amrf_energy(np.array(bits), sims, edges, weights, lam)
        if best is None or e < best[0]:
            best = (e, np.array(bits, dtype=bool))
    return best


@pytest.mark.parametrize("solver", SOLVERS)
def test_min_cut_equals_the_brute_force_minimum_on_random_graphs(solver):
    rng = np.random.default_rng(7)
    for trial in range(150):
        n = int(rng.integers(1, 11))
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        edges = np.array([p for p in pairs if rng.random() < 0.4], dtype=np.int64).reshape(-1, 2)
        weights = rng.random(len(edges))
        sims = rng.random(n)
        lam = float(rng.choice([0.1, 1.0, 3.0]))  # strong terms too, so the cut matters
        labels = min_cut_labels(sims, edges, weights, lam, solver)
        best_energy, best_labels = brute_force(sims, edges, weights, lam)
        assert amrf_energy(labels, sims, edges, weights, lam) == pytest.approx(best_energy,
                                                                                abs=1e-9)
        assert np.array_equal(labels, best_labels), trial  # random floats: one minimiser


def test_strong_smoothing_pulls_a_weak_node_to_its_neighbours_label():
    sims = np.array([0.9, 0.45, 0.9])
    edges = np.array([[0, 1], [1, 2]])
    assert min_cut_labels(sims, edges, np.ones(2), 0.0, "builtin").tolist() == [True, False, True]
    for solver in SOLVERS:
        assert min_cut_labels(sims, edges, np.ones(2), 0.1, solver).tolist() == [True] * 3


def test_solver_names():
    assert resolve_solver("auto") == "pymaxflow"  # installed by scripts/install.sh
    with pytest.raises(ConfigError) as err:
        resolve_solver("qpbo")
    assert err.value.field == "min_cut" and "builtin" in err.value.message


# ------------------------------------------------------------------ hand-built graphs

def tree_graph(spec, size=(640.0, 480.0)):
    """``spec``: {name: (box, parent name or None, level)}; the root is added last.
    Returns the graph and a name -> id map."""
    names = list(spec)
    ids = {name: i for i, name in enumerate(names)}
    nodes = [Node(i, spec[name][0], spec[name][2], "segment") for i, name in enumerate(names)]
    root = len(nodes)
    nodes.append(Node(root, (0.0, 0.0) + size, 5, "root"))
    inclusion = [(ids[n], ids[spec[n][1]] if spec[n][1] else root) for n in names]
    ids["root"] = root
    return AreaGraph(nodes, inclusion, [], size, (80 ** 2, 130 ** 2, 256 ** 2, 390 ** 2, 560 ** 2)), ids


G0_SPEC = {"A": ((0.0, 0.0, 320.0, 480.0), None, 3), "B": ((320.0, 0.0, 640.0, 480.0), None, 3),
           "a1": ((0.0, 0.0, 160.0, 200.0), "A", 1), "a2": ((0.0, 200.0, 160.0, 400.0), "A", 1),
           "x": ((10.0, 10.0, 100.0, 100.0), "a1", 0)}
G1_SPEC = {"C": ((0.0, 0.0, 320.0, 480.0), None, 3), "D": ((320.0, 0.0, 640.0, 480.0), None, 3),
           "c1": ((0.0, 0.0, 160.0, 200.0), "C", 1), "d1": ((320.0, 0.0, 480.0, 200.0), "D", 1),
           "d2": ((320.0, 200.0, 480.0, 400.0), "D", 1), "y": ((330.0, 10.0, 420.0, 100.0), "d1", 0)}


class Lookup:
    """Similarities from a table (the pruning logic is under test, not the similarity)."""

    def __init__(self, table, default=0.5):
        self.table, self.default, self.calls = table, default, []

    def __call__(self, pairs):
        self.calls.extend(map(tuple, pairs.tolist()))
        return np.array([self.table.get(tuple(p), self.default) for p in pairs.tolist()])


def test_inclusion_depths_put_parents_above_children():
    g, ids = tree_graph(G0_SPEC)
    d = inclusion_depths(g)
    assert d[ids["root"]] == 0 and d[ids["A"]] == 1 and d[ids["a1"]] == 2 and d[ids["x"]] == 3


def test_pruning_skips_exactly_the_children_pairs_of_a_dissimilar_pair():
    g0, i0 = tree_graph(G0_SPEC)
    g1, i1 = tree_graph(G1_SPEC)
    table = {(i0["A"], i1["D"]): 0.01}       # A and D do not match: T_as = 0.05
    lookup = Lookup(table)
    m = SimilarityMatrix(g0, g1, lookup, threshold=0.05, prune=True)
    everything = [(i, j) for i in range(len(g0)) for j in range(len(g1))]
    m.request(everything)
    children = {(h, k) for h in (i0["a1"], i0["a2"]) for k in (i1["d1"], i1["d2"])}
    grandchildren = {(i0["x"], i1["y"])}     # zeros are under T_as too: pruned recursively
    skipped = children | grandchildren
    assert set(lookup.calls) == set(everything) - skipped
    assert len(lookup.calls) == len(set(lookup.calls)) == m.evaluations  # each pair once
    assert m.skipped == len(skipped)
    assert all(m[p] == 0.0 for p in skipped)
    assert m[i0["a1"], i1["c1"]] == 0.5
    # without pruning everything is computed
    plain = SimilarityMatrix(g0, g1, Lookup(table), threshold=0.05, prune=False)
    plain.request(everything)
    assert plain.evaluations == len(everything) and plain.skipped == 0


def test_a_child_pair_asked_for_alone_is_pruned_through_its_ancestors():
    g0, i0 = tree_graph(G0_SPEC)
    g1, i1 = tree_graph(G1_SPEC)
    lookup = Lookup({(i0["A"], i1["D"]): 0.0})
    m = SimilarityMatrix(g0, g1, lookup, threshold=0.05, prune=True)
    m.request([(i0["a1"], i1["d1"])])
    # its ancestors were computed first, top-down; the pair itself never was
    assert lookup.calls == [(i0["root"], i1["root"]), (i0["A"], i1["D"])]
    assert m[i0["a1"], i1["d1"]] == 0.0 and m.skipped == 1 and m.evaluations == 2
    with pytest.raises(KeyError):
        m[i0["B"], i1["C"]]


def test_global_energy_on_a_hand_built_graph():
    g0, i0 = tree_graph(G0_SPEC)
    g1, i1 = tree_graph(G1_SPEC)
    # adjacency: a1 - a2 in graph 0, d1 - d2 in graph 1
    g0 = AreaGraph(g0.nodes, g0.inclusion, [(i0["a1"], i0["a2"])], g0.image_size, g0.levels)
    g1 = AreaGraph(g1.nodes, g1.inclusion, [(i1["d1"], i1["d2"])], g1.image_size, g1.levels)
    sims = {("a1", "d1"): 0.8, ("A", "D"): 0.6, ("root", "root"): 0.9, ("x", "y"): 0.3,
            ("a2", "d2"): 0.7, ("a1", "c1"): 0.9}
    table = {(i0[a], i1[b]): v for (a, b), v in sims.items()}
    sim = lambda u, r: table.get((u, r), 0.0)  # noqa: E731
    src, h = i0["a1"], i1["d1"]
    assert relation_pairs(g0, g1, src, [h]) == {(src, h), (i0["A"], i1["D"]), (i0["x"], i1["y"]),
                                                (i0["a2"], i1["d2"])}
    # self 1-0.8, parents min(1-0.6), children 1-0.3, neighbours 1-0.7
    expected = (4 * 0.2 + 2 * 0.4 + 2 * 0.7 + 2 * 0.3) / 10
    assert global_energy(g0, g1, src, h, sim, (4, 2, 2, 2)) == pytest.approx(expected)
    # c1 has no children and no neighbours: each missing relation counts 1
    c1 = i1["c1"]
    expected_c1 = (4 * 0.1 + 2 * (1 - 0.0) + 2 * 1 + 2 * 1) / 10  # parents A-C unknown: sim 0
    assert global_energy(g0, g1, src, c1, sim, (4, 2, 2, 2)) == pytest.approx(expected_c1)
    # mu weighs E_self: with mu = 0 the self term drops out
    assert global_energy(g0, g1, src, h, sim, (0, 2, 2, 2)) == pytest.approx((0.8 + 1.4 + 0.6) / 6)


def test_candidate_selection_and_box_fusion():
    assert select_candidates([0.5, 0.4], 0.35, 0.1).size == 0      # all above T_Emax
    assert select_candidates([], 0.35, 0.1).size == 0
    assert select_candidates([0.30, 0.2, 0.31, 0.5], 0.35, 0.1).tolist() == [0, 1]
    boxes = np.array([[0, 0, 100, 100], [100, 0, 200, 100]], float)
    assert fuse_boxes(boxes, np.array([0.0, 0.5])) == pytest.approx((100 / 3, 0, 100 + 100 / 3, 100))


# ------------------------------------------------------------------ real pairs

@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    return Pipeline(cache=Cache(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="module")
def rgbd(data_dir):
    return load_set(data_dir / "rgbd")


def pair_images(rgbd, pair_id):
    pair = next(p for p in rgbd.pairs if p.id == pair_id)
    depth = cv2.imread(str(pair.depth0), cv2.IMREAD_UNCHANGED)  # raw, as the metrics take it
    return pair, read_image(pair.image0), read_image(pair.image1), depth


def test_mesa_areas_overlap_the_ground_truth_and_pruning_saves_evaluations(pipeline, rgbd):
    pair, im0, im1, depth = pair_images(rgbd, "rgbd_4_5")
    # the 16x16 prompt grid (preset balanced): a graph rich enough for several area matches
    # (the CPU default's 8x8 finds one here), so that de-duplication has something to do
    g0, _ = pipeline.graph(im0, conf={"preset": "balanced"})
    g1, _ = pipeline.graph(im1, conf={"preset": "balanced"})
    mesa = MESA(device="cpu")
    timings, counts = {}, {}
    out = mesa.match_areas(im0, im1, g0, g1, timings=timings, counts=counts)
    assert {"features", "image_matching", "similarity", "graph_cut", "energy", "total"} <= set(timings)
    assert len(out) >= 2 and counts["matches"] == len(out)
    for m in out:
        assert 0 < m.score <= 1 and m.direction in ("0to1", "1to0")
        gt = _reprojected_box(pair, m.box0, im1.shape, depth)
        assert gt is not None and box_iou(gt, m.box1) > 0.6, (m, gt)
    # de-duplicated: no two results share both boxes
    for a, b in itertools.combinations(out, 2):
        assert not (box_iou(a.box0, b.box0) > 0.8 and box_iou(a.box1, b.box1) > 0.8)
    unpruned_counts = {}
    unpruned = MESA({"prune": False}, device="cpu").match_areas(im0, im1, g0, g1,
                                                                counts=unpruned_counts)
    assert counts["similarity_evaluations"] < unpruned_counts["similarity_evaluations"]
    assert counts["similarity_pruned"] > 0 and unpruned_counts["similarity_pruned"] == 0
    assert len(unpruned) >= 1
    # the built-in solver finds the same areas (exact minimisers of the same energies)
    assert MESA({"min_cut": "builtin"}, device="cpu").match_areas(im0, im1, g0, g1) == out


def test_mesa_end_to_end_pose_against_ground_truth(pipeline, data_dir):
    row = json.loads((data_dir / "rgbd" / "pairs.jsonl").read_text().splitlines()[0])
    a, b = read_image(data_dir / "rgbd" / row["image0"]), read_image(data_dir / "rgbd" / row["image1"])
    result = pipeline.match(a, b, area="mesa", matcher="xfeat", size=480, K0=row["K0"], K1=row["K1"])
    assert result.n_area_pairs >= 1 and result.areas
    assert result.settings["area"] == "mesa" and len(result.matches) > 200
    err_R, err_t = pose_error_deg(result.pose, np.array(row["T_0to1"]))
    assert max(err_R, err_t) < 15.0
    hits = pipeline.prepare(a, "mesa")  # and the default matcher XFeat*'s features at 640
    assert set(hits) == {"features", "segmentation"} and hits["segmentation"] is True


@pytest.mark.parametrize("area_conf", [
    {"max_energy": 0.0},          # every energy above T_Emax
    {"similarity": "crops"},      # XFeat crop similarities stay under 0.5: the cut is empty
    {"source_level": 4},          # no source areas at that level
])
def test_nothing_matched_gives_zero_areas_and_the_whole_image_fallback(pipeline, data_dir,
                                                                       area_conf):
    row = json.loads((data_dir / "rgbd" / "pairs.jsonl").read_text().splitlines()[0])
    a, b = read_image(data_dir / "rgbd" / row["image0"]), read_image(data_dir / "rgbd" / row["image1"])
    result = pipeline.match(a, b, area="mesa", matcher="xfeat", size=480, area_conf=area_conf)
    assert result.n_area_pairs == 0 and result.areas == () and result.fallback_used
    assert len(result.matches) > 200 and result.F is not None


def test_blank_images_have_no_source_areas(pipeline):
    blank = np.full((480, 640, 3), 90, np.uint8)
    result = pipeline.match(blank, blank, area="mesa", matcher="sift")
    assert result.n_area_pairs == 0 and result.fallback_used and len(result.matches) == 0


def test_bad_mesa_settings_are_clear_errors():
    for conf, field in [({"similarity": "learned"}, "similarity"), ({"max_energy": 2.0}, "max_energy"),
                        ({"energy_weights": (1, 1, 1)}, "energy_weights"),
                        ({"min_cut": "qpbo"}, "min_cut"), ({"smoothness": -1.0}, "smoothness")]:
        with pytest.raises(ConfigError) as err:
            get_area_matcher("mesa", conf, device="cpu")
        assert err.value.field == field


def test_a_planar_rectified_area_does_not_crash_the_fusion(pipeline, data_dir):
    """middlebury_ArtL: MESA's area gives XFeat+LighterGlue matches on which OpenCV's
    MAGSAC++ asserts; the fusion falls back to RANSAC and answers."""
    stereo = load_set(data_dir / "stereo_rectified")
    pair = next(p for p in stereo.pairs if p.id == "middlebury_ArtL")
    result = pipeline.match(read_image(pair.image0), read_image(pair.image1), area="mesa",
                            matcher="xfeat_lighterglue", size=480)
    assert result.areas and result.F is not None and len(result.matches) > 100
    dy = np.abs(result.matches.points1[:, 1] - result.matches.points0[:, 1])
    assert np.median(dy) < 1.0  # rectified: matches stay on their rows
