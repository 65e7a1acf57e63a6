"""Area Graph: pre-processing, levels, links, completion, elbow, invariants on real images."""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import cv2
import numpy as np
import pytest

from a2pm.area_graph import AreaGraph, Node, cluster_points, elbow_k
from a2pm.area_graph.boxes import box_sizes, expand_box
from a2pm.area_graph.clustering import inertia_curve
from a2pm.area_graph.links import classify_links, overlap_ratios, size_levels
from a2pm.area_graph.preprocess import fuse_screened, remove_duplicates
from a2pm.errors import ConfigError, InputError

TL = AreaGraph.default_conf["levels"]
ROOT_LEVEL = len(TL)


def by_box(graph):
    return {n.box: n for n in graph.nodes}


# ------------------------------------------------------------------ pre-processing

def test_screened_small_area_is_fused_with_nearest_candidate():
    boxes = np.array([[0, 0, 100, 100],      # candidate, centre (50, 50)
                      [400, 300, 500, 400],  # candidate, far away
                      [110, 10, 150, 40]])   # 1200 px < 80^2: screened, nearest is the first
    out = fuse_screened(boxes, 80 ** 2, 4.0)
    np.testing.assert_array_equal(out, [[0, 0, 150, 100], [400, 300, 500, 400]])


def test_fusion_repeats_until_nothing_is_screened():
    boxes = np.array([[0, 0, 90, 90],          # candidate
                      [90, 0, 450, 20],        # aspect 18: screened, nearest is the first
                      [500, 0, 600, 100],      # candidate
                      [0, 300, 200, 480]])     # candidate
    # Round 1: (0,0,450,90) has aspect 5 -> screened; round 2: fused with (500,0,600,100)
    # into (0,0,600,100), aspect 6 -> screened; round 3: fused with the last one.
    out = fuse_screened(boxes, 80 ** 2, 4.0)
    np.testing.assert_array_equal(out, [[0, 0, 600, 480]])


def test_lone_screened_area_is_dropped_and_all_screened_are_merged():
    assert len(fuse_screened(np.array([[0, 0, 10, 10]]), 80 ** 2, 4.0)) == 0
    out = fuse_screened(np.array([[0, 0, 60, 60], [60, 0, 120, 60], [300, 300, 310, 310]]),
                        80 ** 2, 4.0)
    # The smallest (the 10x10 one) goes into its nearest; the rest merge until one passes.
    assert len(out) == 1 and box_sizes(out)[0] >= 80 ** 2


def test_near_duplicates_keep_the_larger_box():
    boxes = np.array([[0, 0, 200, 200], [10, 10, 220, 205], [300, 0, 500, 200],
                      [300, 60, 500, 260]])  # corners 60 px apart: not a duplicate
    out = remove_duplicates(boxes, 50.0)
    np.testing.assert_array_equal(out, boxes[1:])


# ------------------------------------------------------------------ levels and links

def test_levels_follow_thresholds():
    sizes = [5000, 6400, 16899, 16900, 65535.9, 65536, 152099, 152100, 313600, 10 ** 7]
    assert size_levels(sizes, TL).tolist() == [-1, 0, 0, 1, 1, 2, 2, 3, 4, 4]


def test_link_prediction_rules():
    a = np.array([[0, 0, 100, 100]], float)
    assert overlap_ratios(a, np.array([[0, 0, 200, 200]]))[0, 0] == 1.0
    cases = {
        (0, 0, 200, 200): "a_in_b",        # delta 1
        (20, 0, 220, 200): "a_in_b",       # delta 0.8 exactly: inclusion
        (50, 50, 250, 250): "adjacent",    # delta 0.25
        (90, 0, 190, 100): "none",         # delta 0.1 exactly: no edge
        (95, 95, 195, 195): "none",        # delta 0.0025
        (10, 0, 110, 100): "adjacent",     # equal sizes, delta 0.9: neither is larger
    }
    for box, want in cases.items():
        a_in_b, b_in_a, adj = classify_links(a, np.array([box], float), 0.1, 0.8)
        got = "a_in_b" if a_in_b[0, 0] else "b_in_a" if b_in_a[0, 0] else \
            "adjacent" if adj[0, 0] else "none"
        assert got == want, box
    _, b_in_a, _ = classify_links(np.array([[0, 0, 200, 200]], float), a, 0.1, 0.8)
    assert b_in_a[0, 0]


# ------------------------------------------------------------------ expansion

def test_expansion_branches_and_border():
    # Both sides below s: a square of side s around the same centre.
    np.testing.assert_allclose(expand_box([270, 190, 370, 290], 130, 640, 480),
                               [255, 175, 385, 305])
    # W >= s: H = s^2 / W, centre kept.
    np.testing.assert_allclose(expand_box([100, 100, 300, 160], 130, 640, 480),
                               [100, 87.75, 300, 172.25])
    # H >= s: W = s^2 / H.
    np.testing.assert_allclose(expand_box([100, 100, 160, 300], 130, 640, 480),
                               [87.75, 100, 172.25, 300])
    # At the border the centre moves so the box fits.
    np.testing.assert_allclose(expand_box([0, 0, 100, 100], 130, 640, 480), [0, 0, 130, 130])
    np.testing.assert_allclose(expand_box([560, 400, 640, 480], 130, 640, 480),
                               [510, 350, 640, 480])
    # Larger than the image in one direction: clipped there only.
    np.testing.assert_allclose(expand_box([0, 200, 600, 300], 560, 640, 480), [0, 0, 600, 480])


def test_single_orphan_is_expanded_level_by_level_with_moving_centre():
    g = AreaGraph.build([[0, 0, 100, 100]], (640, 480))
    boxes = [n.box for n in g.nodes]
    assert boxes == [(0, 0, 100, 100), (0, 0, 130, 130), (0, 0, 256, 256), (0, 0, 390, 390),
                     (0, 0, 640, 480)]
    assert [n.level for n in g.nodes] == [0, 1, 2, 3, ROOT_LEVEL]
    assert [n.origin for n in g.nodes] == ["segment", "expanded", "expanded", "expanded", "root"]
    # Inclusion edges: every smaller box is in every larger one; the root takes the top.
    assert g.parents(0) == (1, 2, 3) and g.parents(1) == (2, 3) and g.parents(2) == (3,)
    assert g.parents(3) == (g.root.id,) and g.children(g.root.id) == (3,)
    assert g.adjacency == ()


def test_boxes_are_converted_to_the_640x480_frame_and_back():
    # 1280x480: x is halved in the frame. 200x100 px is 100x100 there: level 0.
    g = AreaGraph.build([[0, 0, 200, 100]], (1280, 480))
    assert g.nodes[0].level == 0
    assert g.nodes[1].box == (0, 0, 260, 130) and g.nodes[1].level == 1
    assert g.root.box == (0, 0, 1280, 480)
    # 100x100 px there is 50x100 in the frame: 5000 < 80^2, so it is screened out.
    g = AreaGraph.build([[0, 0, 100, 100], [400, 0, 800, 300]], (1280, 480))
    assert [n.box for n in g.nodes if n.origin == "segment"] == [(0, 0, 800, 300)]


def test_orphan_clusters_are_fused_into_outer_boxes():
    g1 = [(10, 10, 100, 100), (110, 10, 200, 100), (10, 110, 100, 200)]
    g2 = [(400, 250, 490, 340), (500, 250, 590, 340), (400, 350, 490, 440)]
    g = AreaGraph.build(g1 + g2, (640, 480))
    nodes = by_box(g)
    f1, f2 = nodes[(10, 10, 200, 200)], nodes[(400, 250, 590, 440)]
    top = nodes[(10, 10, 590, 440)]
    assert (f1.origin, f1.level) == ("fused", 1) and (f2.origin, f2.level) == ("fused", 1)
    # The two level-1 orphans are too few for an elbow: one cluster, fused once more.
    assert (top.origin, top.level) == ("fused", 3)
    assert len(g) == 10
    for box in g1:
        assert g.parents(nodes[box].id) == (f1.id, top.id)
    for box in g2:
        assert g.parents(nodes[box].id) == (f2.id, top.id)
    assert g.parents(f1.id) == (top.id,) and g.parents(top.id) == (g.root.id,)
    assert g.adjacency == ()


def test_fused_box_that_stays_in_its_level_is_expanded():
    # delta = 0.4: adjacent, two orphans; the outer box (160x100 = 16000) is still level 0.
    g = AreaGraph.build([[100, 100, 200, 200], [160, 100, 260, 200]], (640, 480))
    assert g.adjacency == ((0, 1),)
    fused = g.nodes[2]
    assert fused.origin == "fused" and fused.level == 1
    np.testing.assert_allclose(fused.box, [100, 97.1875, 260, 202.8125])
    assert g.parents(0)[0] == 2 and g.parents(1)[0] == 2


def test_empty_input_gives_only_the_root():
    for empty in ([], np.zeros((0, 4))):
        g = AreaGraph.build(empty, (1241, 376))
        assert len(g) == 1
        assert g.root == Node(0, (0.0, 0.0, 1241.0, 376.0), ROOT_LEVEL, "root")
        assert g.parents(0) == () and g.nodes_at_level(ROOT_LEVEL) == (g.root,)


@pytest.mark.parametrize("boxes, size, field", [
    (np.zeros((3, 3)), (640, 480), "boxes"),
    ([[0, 0, 10]], (640, 480), "boxes"),
    ([[0, 0, np.nan, 10]], (640, 480), "boxes"),
    ([[0, 0, np.inf, 10]], (640, 480), "boxes"),
    ([[50, 0, 10, 10]], (640, 480), "boxes"),
    ([[700, 0, 800, 100]], (640, 480), "boxes"),
    ([["a", 0, 1, 1]], (640, 480), "boxes"),
    ([[0, 0, 10, 10]], (0, 480), "image_size"),
    ([[0, 0, 10, 10]], (640, -1), "image_size"),
    ([[0, 0, 10, 10]], (640, np.nan), "image_size"),
    ([[0, 0, 10, 10]], (640,), "image_size"),
    ([[0, 0, 10, 10]], None, "image_size"),
])
def test_invalid_input_names_the_field(boxes, size, field):
    with pytest.raises(InputError) as err:
        AreaGraph.build(boxes, size)
    assert err.value.field == field and err.value.status == 400


def test_conf_is_checked():
    with pytest.raises(ConfigError) as err:
        AreaGraph.build([], (640, 480), {"min_sise": 10})
    assert err.value.field == "min_sise"
    with pytest.raises(ConfigError):
        AreaGraph.build([], (640, 480), {"levels": [100, 50]})
    with pytest.raises(ConfigError):
        AreaGraph.build([], (640, 480), {"delta_low": 0.9})
    g = AreaGraph.build([[0, 0, 100, 100]], (640, 480), {"levels": [80 ** 2, 256 ** 2]})
    assert [n.box for n in g.nodes] == [(0, 0, 100, 100), (0, 0, 256, 256), (0, 0, 640, 480)]
    assert g.root.level == 2


# ------------------------------------------------------------------ elbow and k-means

def test_elbow_is_the_farthest_point_below_the_chord():
    curve = [100, 30, 10, 8, 6, 4, 2, 0]
    assert elbow_k(curve) == 3  # the largest drop (reference code) would say 2
    assert elbow_k([1000, 200, 150, 120, 100]) == 2
    assert elbow_k(np.array(curve) * 1e-6) == 3  # does not depend on the scale
    assert elbow_k([4, 3, 2, 1, 0]) == 1   # a straight line has no elbow
    assert elbow_k([10, 9.9, 9.5, 0]) == 1  # concave: nothing below the chord
    assert elbow_k([7, 0]) == 1 and elbow_k([3]) == 1 and elbow_k([0, 0, 0]) == 1


def test_kmeans_with_elbow_finds_three_blobs_deterministically():
    rng = np.random.default_rng(1)
    centres = np.array([[50, 50], [500, 60], [300, 400]], float)
    pts = np.concatenate([c + rng.normal(0, 8, (5, 2)) for c in centres])
    labels = cluster_points(pts, seed=0)
    assert len(set(labels.tolist())) == 3
    for blob in range(3):
        assert len(set(labels[blob * 5:(blob + 1) * 5].tolist())) == 1
    assert np.array_equal(labels, cluster_points(pts, seed=0))
    _, inertias = inertia_curve(pts, seed=0)
    assert inertias[-1] == 0 and np.all(np.diff(inertias) <= 0)


# ------------------------------------------------------------------ real images

def boxes_from_image(path: Path, bins: int = 10, min_area: int = 900):
    """Boxes of connected regions of a quantised, blurred image (a stand-in for SAM)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, f"cannot read the test image {path}"
    h, w = img.shape
    small = cv2.GaussianBlur(cv2.resize(img, (640, 480), interpolation=cv2.INTER_AREA), (7, 7), 0)
    quant = (small.astype(np.int32) * bins // 256).astype(np.uint8)
    out = []
    for value in range(bins):
        _, _, stats, _ = cv2.connectedComponentsWithStats((quant == value).astype(np.uint8),
                                                          connectivity=8)
        for x, y, bw, bh, area in stats[1:]:
            if area >= min_area:
                out.append([x * w / 640, y * h / 480, (x + bw) * w / 640, (y + bh) * h / 480])
    return np.array(out), (w, h)


REAL = [("rgbd/color/1.png", 10), ("rgbd/color/1.png", 4),
        ("kitti00/image_0/000000.png", 10), ("kitti00/image_0/000000.png", 6)]


def check_invariants(g: AreaGraph):
    w, h = g.image_size
    boxes = g.boxes()
    frame = boxes * np.array([640 / w, 480 / h, 640 / w, 480 / h])
    sizes = box_sizes(frame)
    root = g.root.id
    # Boxes inside the image and well formed.
    assert np.all(boxes[:, :2] >= 0) and np.all(boxes[:, 2] <= w) and np.all(boxes[:, 3] <= h)
    assert np.all(boxes[:, 2] > boxes[:, 0]) and np.all(boxes[:, 3] > boxes[:, 1])
    # Levels consistent with sizes (measured in the 640x480 frame).
    levels = size_levels(sizes[:-1], TL)
    assert [n.level for n in g.nodes[:-1]] == levels.tolist()
    assert g.root.level == ROOT_LEVEL and g.root.box == (0, 0, w, h) and root == len(g) - 1
    # Every inclusion edge points to a larger box that nearly contains the child.
    for c, p in g.inclusion:
        assert sizes[p] > sizes[c]
        assert p == root or overlap_ratios(frame[[c]], frame[[p]])[0, 0] >= 0.8
    # Between non-root nodes, the edges are exactly those of the link rules.
    a_in_b, _, adj = classify_links(frame[:-1], frame[:-1], 0.1, 0.8)
    incl = {(c, p) for c, p in g.inclusion if p != root}
    assert incl == {(int(i), int(j)) for i, j in zip(*np.nonzero(a_in_b))}
    assert set(g.adjacency) == {(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(adj, 1)))}
    # Completion: every node but the root has a parent in a higher level ...
    for n in g.nodes[:-1]:
        assert any(g.nodes[p].level > n.level for p in g.parents(n.id)), n
    # ... so every node reaches the root through inclusion edges.
    seen, todo = {root}, deque([root])
    while todo:
        for c in g.children(todo.popleft()):
            if c not in seen:
                seen.add(c)
                todo.append(c)
    assert seen == set(range(len(g)))


@pytest.mark.parametrize("name, bins", REAL)
def test_invariants_on_real_images(data_dir, name, bins):
    boxes, size = boxes_from_image(data_dir / name, bins)
    assert len(boxes) >= 10
    g = AreaGraph.build(boxes, size)
    check_invariants(g)
    assert len(g.nodes_at_level(0)) + len(g.nodes_at_level(1)) > 0
    # Deterministic, and JSON round trip.
    again = AreaGraph.build(boxes, size)
    assert again.to_dict() == g.to_dict()
    text = json.dumps(g.to_dict())
    back = AreaGraph.from_dict(json.loads(text))
    assert back.nodes == g.nodes and back.inclusion == g.inclusion
    assert back.adjacency == g.adjacency and back.image_size == g.image_size


def test_real_images_exercise_completion(data_dir):
    origins = set()
    for name, bins in REAL:
        boxes, size = boxes_from_image(data_dir / name, bins)
        origins |= {n.origin for n in AreaGraph.build(boxes, size).nodes}
    assert origins == {"segment", "fused", "expanded", "root"}


def test_invariants_on_random_box_sets():
    rng = np.random.default_rng(7)
    for trial in range(25):
        w, h = [(640, 480), (1241, 376), (300, 900)][trial % 3]
        n = int(rng.integers(1, 40))
        xy = rng.uniform(0, 1, (n, 2)) * [w, h]
        wh = rng.uniform(0.02, 0.6, (n, 2)) * [w, h]
        boxes = np.concatenate([xy, np.minimum(xy + wh, [w, h])], axis=1)
        check_invariants(AreaGraph.build(boxes, (w, h)))


def test_cluster_whose_outer_box_is_the_whole_image_is_expanded_member_by_member():
    g = AreaGraph.build([[0, 0, 100, 100], [540, 380, 640, 480]], (640, 480))
    nodes = by_box(g)
    assert nodes[(0, 0, 130, 130)].origin == "expanded"
    assert nodes[(510, 350, 640, 480)].origin == "expanded"
    assert all(n.box != (0, 0, 640, 480) for n in g.nodes[:-1])
    check_invariants(g)
