"""Area similarity for MESA (SPEC 4): training-free, from coarse patch matches.

``Sim(a0, a1) = sigma_0 * sigma_1``, each *activity* sigma the share of an area's
patches that appear in the other area; an activity under 0.1 counts as 0.  Two
ways to find where patches appear:

``image`` (:func:`image_similarities`, the default, **choice**)
    The mutual dual-softmax patch matches of the two whole images (XFeat's
    cached 1/8 descriptor maps, the relation DMESA computes once per pair).
    ``sigma_0`` = of the patches of ``a0`` that have a confident match
    (confidence >= the coarse matcher's ``min_confidence``) anywhere in image 1,
    the share whose match lands inside ``a1``; likewise ``sigma_1``.  Each
    denominator is at least ``min_support`` matches, so an area with two
    matches cannot score 1.  On the first 10 rgbd pairs' level-1 sources this
    ranked the ground-truth target first for 69 % (median Sim of the true
    target 0.50, of the best wrong one 0.13) against 53 % for ``crops``
    (0.16 vs 0.14): matches compete over the whole image, not only within two
    small crops.

``crops`` (:func:`crop_similarities`, SPEC 4's wording)
    Both areas are cut as squares around their boxes, resized to the same
    ``crop_size`` (:func:`~a2pm.area_matchers.coarse.square_crops`), described
    by XFeat's 1/8 descriptor map and matched with the dual-softmax mutual nearest
    neighbours of :mod:`a2pm.area_matchers.coarse`, the crops' context included.
    ``sigma_0`` is the share of ``a0``'s patches (centres inside the box) with a
    match of confidence > ``crop_min_confidence`` landing inside ``a1``; likewise
    ``sigma_1``.  Mutual matches are one-to-one, so with ``M`` such matches
    ``Sim = M^2 / (n_0 n_1)``, symmetric in the two areas.  XFeat's dual-softmax
    confidences on two 24x24 grids rarely reach LoFTR's 0.3 (median ~0.2 for a
    true pair), which is one reason this is not the default.

:class:`SimilarityMatrix` is the matrix ``M_S`` of the paper's Area Bayesian
Network: entries are computed on demand, in batches, and a computed (or pruned)
entry under ``T_as`` sets all its children pairs to 0 without computing them.
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np
import torch

from ..area_graph import AreaGraph
from .coarse import CropFeatures, mutual_dual_softmax

__all__ = ["image_similarities", "crop_similarities", "SimilarityMatrix", "inclusion_depths"]


def image_similarities(inside0: np.ndarray, inside1: np.ndarray, pairs: np.ndarray,
                       min_support: float, min_activity: float) -> np.ndarray:
    """``Sim`` of each ``(i, j)`` in ``pairs`` from image-level patch matches.

    ``inside0``: ``M x n0`` bool, match m's image-0 patch lies in node i's box;
    ``inside1``: ``M x n1`` the same in image 1.  Returns K floats in [0, 1].
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros(0)
    a, b = inside0[:, pairs[:, 0]], inside1[:, pairs[:, 1]]
    both = (a & b).sum(axis=0).astype(np.float64)
    s0 = both / np.maximum(a.sum(axis=0), min_support)
    s1 = both / np.maximum(b.sum(axis=0), min_support)
    s0[s0 < min_activity] = 0.0
    s1[s1 < min_activity] = 0.0
    return np.clip(s0 * s1, 0.0, 1.0)


def crop_similarities(crops0: CropFeatures, crops1: CropFeatures, pairs: np.ndarray,
                      temperature: float, min_confidence: float, min_activity: float,
                      max_elements: int) -> np.ndarray:
    """``Sim`` of each ``(i, j)`` in ``pairs`` (K x 2): crop i of ``crops0`` against crop j
    of ``crops1``.  Returns K floats in [0, 1]."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if len(pairs) == 0:
        return np.zeros(0)
    dev = crops0.descriptors.device
    i = torch.from_numpy(pairs[:, 0]).to(dev)
    j = torch.from_numpy(pairs[:, 1]).to(dev)
    best, conf = mutual_dual_softmax(crops0.descriptors[i], crops1.descriptors[j], temperature,
                                     max_elements)
    best, conf = best.cpu().numpy(), conf.cpu().numpy()
    inside0 = crops0.inside[pairs[:, 0]]
    inside1 = crops1.inside[pairs[:, 1]]
    lands = np.take_along_axis(inside1, best, axis=1)
    m = (inside0 & lands & (conf > min_confidence)).sum(axis=1).astype(np.float64)
    n0 = np.maximum(inside0.sum(axis=1), 1)
    n1 = np.maximum(inside1.sum(axis=1), 1)
    s0, s1 = m / n0, m / n1
    s0[s0 < min_activity] = 0.0
    s1[s1 < min_activity] = 0.0
    return np.clip(s0 * s1, 0.0, 1.0)


def inclusion_depths(graph: AreaGraph) -> np.ndarray:
    """Per node, the longest chain of inclusion edges up to a node without parents
    (the root: 0).  A parent's depth is always below its child's."""
    n = len(graph)
    depth = np.full(n, -1, dtype=np.int64)
    for start in range(n):
        stack = [start]
        while stack:  # iterative post-order: parents first
            node = stack[-1]
            pending = [p for p in graph.parents(node) if depth[p] < 0]
            if pending:
                stack.extend(pending)
                continue
            stack.pop()
            if depth[node] < 0:
                depth[node] = 1 + max((depth[p] for p in graph.parents(node)), default=-1)
    return depth


class SimilarityMatrix:
    """``M_S`` over the nodes of ``graph0`` (rows) and ``graph1`` (columns).

    ``evaluate(pairs)`` computes the similarities of a K x 2 array of pairs.
    :meth:`request` acquires pairs in waves of increasing inclusion depth
    (``depth0(i) + depth1(j)``), so that a pair's parent pairs are known before
    it; with ``prune`` the ancestors of every requested pair are requested too,
    and each entry under ``threshold`` (T_as) zeroes its children pairs,
    ``ch0(i) x ch1(j)``, recursively (a zero is under T_as as well).
    ``evaluations`` counts the similarities computed, ``skipped`` the requested
    pairs that pruning answered without computing.
    """

    def __init__(self, graph0: AreaGraph, graph1: AreaGraph,
                 evaluate: Callable[[np.ndarray], np.ndarray], threshold: float = 0.05,
                 prune: bool = True):
        self.graph0, self.graph1 = graph0, graph1
        self._evaluate = evaluate
        self.threshold = float(threshold)
        self.prune = bool(prune)
        self.values = np.full((len(graph0), len(graph1)), np.nan)
        self.pruned = np.zeros(self.values.shape, dtype=bool)
        self.depth0 = inclusion_depths(graph0)
        self.depth1 = inclusion_depths(graph1)
        self.requested = np.zeros(self.values.shape, dtype=bool)
        self.evaluations = 0

    @property
    def skipped(self) -> int:
        """Requested pairs that pruning answered without computing them."""
        return int((self.requested & self.pruned).sum())

    def __getitem__(self, key: tuple[int, int]) -> float:
        value = self.values[key]
        if np.isnan(value):
            raise KeyError(f"similarity {key} was not requested")
        return float(value)

    def _ancestor_pairs(self, pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
        out: set[tuple[int, int]] = set()
        todo = list(pairs)
        while todo:
            i, j = todo.pop()
            for u in self.graph0.parents(i):
                for r in self.graph1.parents(j):
                    if (u, r) not in out and (u, r) not in pairs:
                        out.add((u, r))
                        todo.append((u, r))
        return out

    def _push_zeros(self, i: int, j: int) -> None:
        stack = [(i, j)]
        while stack:
            a, b = stack.pop()
            for h in self.graph0.children(a):
                for k in self.graph1.children(b):
                    if np.isnan(self.values[h, k]):
                        self.values[h, k] = 0.0
                        self.pruned[h, k] = True
                        stack.append((h, k))

    def request(self, pairs: Iterable[tuple[int, int]]) -> None:
        """Make sure every pair in ``pairs`` has a value."""
        wanted = {(int(i), int(j)) for i, j in pairs}
        for p in wanted:
            self.requested[p] = True
        wanted = {p for p in wanted if np.isnan(self.values[p])}
        if not wanted:
            return
        todo = wanted | (self._ancestor_pairs(wanted) if self.prune else set())
        todo = {p for p in todo if np.isnan(self.values[p])}
        waves: dict[int, list[tuple[int, int]]] = {}
        for i, j in todo:
            waves.setdefault(int(self.depth0[i] + self.depth1[j]), []).append((i, j))
        for key in sorted(waves):
            batch = [p for p in waves[key] if np.isnan(self.values[p])]
            if not batch:
                continue
            arr = np.array(sorted(batch), dtype=np.int64)
            sims = np.asarray(self._evaluate(arr), dtype=np.float64)
            self.values[arr[:, 0], arr[:, 1]] = sims
            self.evaluations += len(arr)
            if self.prune:
                for (i, j), s in zip(arr, sims):
                    if s < self.threshold:
                        self._push_zeros(int(i), int(j))
