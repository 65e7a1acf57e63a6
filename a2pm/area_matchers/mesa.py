"""MESA: sparse area matching on the Area Graphs (SPEC section 4).

For each source area (the nodes of image 0's graph at the point-matching level
l* = 1, then image 1's nodes at l* matched the other way):

1. Similarities ``Sim(src, j)`` to every node ``j`` of the target graph, from
   the similarity matrix ``M_S`` of the Area Bayesian Network
   (:class:`~a2pm.area_matchers.similarity.SimilarityMatrix`: filled on demand,
   pruned below T_as = 0.05).  One matrix serves both directions (``Sim`` is
   symmetric), rows = image 0's nodes, columns = image 1's.
2. The AMRF over the target graph (inclusion and adjacency edges, weights
   lambda * IoU, lambda = 0.1) minimised exactly by a minimum cut
   (:mod:`~a2pm.area_matchers.amrf`); the nodes labelled 1 are the candidates.
3. The bidirectional global energy of each candidate with [mu, alpha, beta,
   gamma] = [4, 2, 2, 2] (:mod:`~a2pm.area_matchers.energy`).  No match when the
   lowest exceeds T_Emax = 0.35; else the candidates within T_Er = 0.1 of it
   are fused, weighted by 1 - E_G.
4. Results of both directions, de-duplicated: a pair whose two boxes both have
   IoU > 0.8 with those of a better-scored pair is dropped.

``score`` of an :class:`AreaMatch` **(choice)**: 1 - E_G of the best candidate.

Timings (``match_areas(..., timings=d)``): ``features`` (dense maps or area
crops), ``image_matching`` (image <-> image patch matches; ``image`` similarity
only), ``similarity`` (all ``M_S`` requests), ``graph_cut``, ``energy``,
``total``.  Counts (``counts=d``): ``similarity_evaluations`` (entries
computed), ``similarity_pruned`` (requested entries that pruning answered),
``similarity_requested`` (distinct entries asked for), ``sources``,
``candidates`` (nodes labelled 1, all sources), ``matches``.
"""

from __future__ import annotations

import logging
import time
from types import MappingProxyType
from typing import Any, Callable, Mapping

import numpy as np
import torch

from ..area_graph import AreaGraph
from ..errors import ConfigError
from ..segmentation.boxes import box_iou
from .amrf import SOLVERS, min_cut_labels, resolve_solver
from .base import AreaMatch, AreaMatcher
from .coarse import CoarseMatcher, points_in_box
from .energy import fuse_boxes, global_energy, relation_pairs, select_candidates
from .similarity import SimilarityMatrix, crop_similarities, image_similarities

__all__ = ["MESA", "SIMILARITIES"]

logger = logging.getLogger(__name__)

_COARSE_KEYS = tuple(CoarseMatcher.default_conf)
SIMILARITIES = ("image", "crops")


class MESA(AreaMatcher):
    """Sparse area matching: similarities on the Area Graphs -> min cut -> global energy."""

    name = "mesa"
    default_conf = MappingProxyType({
        "source_level": 1,  # l*, paper implementation details / SPEC 4
        "both_directions": True,  # SPEC 4: then the same with the images swapped
        "similarity": "image",  # choice, see a2pm.area_matchers.similarity: "image" or "crops"
        "min_support": 5,  # choice: activities' denominators count at least 5 matches
        "min_activity": 0.1,  # SPEC 4: an activity under 0.1 counts as 0
        "crop_min_confidence": 0.3,  # SPEC 4 ("crops"): a confident coarse match
        "prune": True,  # Area Bayesian Network pruning (paper section "ABN")
        "prune_threshold": 0.05,  # T_as, paper implementation details
        "smoothness": 0.1,  # lambda of the AMRF's IoU-weighted Potts term (SPEC 4)
        "energy_weights": (4.0, 2.0, 2.0, 2.0),  # [mu, alpha, beta, gamma], paper impl. details
        "max_energy": 0.35,  # T_Emax: 0.35 indoor, 0.30 outdoor, 0.25 driving; SPEC 4 default
        "energy_range": 0.1,  # T_Er, paper implementation details
        "dedup_iou": 0.8,  # SPEC 4: results of the two directions de-duplicated at IoU > 0.8
        "min_cut": "auto",  # "pymaxflow" (GPL) when installed, else "builtin"; see amrf
        **CoarseMatcher.default_conf,
    })

    def __init__(self, conf: Mapping[str, Any] | None = None, device="auto", cache=None):
        super().__init__(conf, device, cache)
        c = self.conf
        if c["source_level"] < 0:
            raise ConfigError("source_level must be >= 0", field="source_level")
        if c["similarity"] not in SIMILARITIES:
            raise ConfigError(f"similarity must be one of {', '.join(SIMILARITIES)}, "
                              f"got {c['similarity']!r}", field="similarity")
        if c["min_support"] < 1:
            raise ConfigError("min_support must be >= 1", field="min_support")
        for key in ("min_activity", "crop_min_confidence", "prune_threshold", "max_energy",
                    "energy_range", "dedup_iou"):
            if not 0 <= c[key] <= 1:
                raise ConfigError(f"{key} must be in [0, 1]", field=key)
        if c["smoothness"] < 0:
            raise ConfigError("smoothness must be >= 0", field="smoothness")
        w = c["energy_weights"]
        if len(w) != 4 or any(v < 0 for v in w) or sum(w) <= 0:
            raise ConfigError("energy_weights must be four non-negative numbers with a "
                              "positive sum", field="energy_weights")
        if c["min_cut"] not in SOLVERS:
            raise ConfigError(f"min_cut must be one of {', '.join(SOLVERS)}", field="min_cut")
        self.solver = resolve_solver(c["min_cut"])
        self.coarse = CoarseMatcher({k: c[k] for k in _COARSE_KEYS}, self.device, self.cache)

    def prepare(self, image: np.ndarray) -> None:
        """The image's dense descriptor map, into the cache (``image`` similarity)."""
        if self.conf["similarity"] == "image":
            with torch.inference_mode():
                self.coarse.image_features(image)

    def describe(self) -> dict:
        return {**super().describe(), "min_cut_solver": self.solver}

    # ------------------------------------------------------------------ flow
    def _match(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph,
               graph1: AreaGraph, timings: dict[str, float], counts: dict[str, int]
               ) -> list[AreaMatch]:
        c = self.conf
        for key in ("features", "image_matching", "similarity", "graph_cut", "energy"):
            timings[key] = 0.0
        for key in ("similarity_evaluations", "similarity_pruned", "similarity_requested",
                    "sources", "candidates", "matches"):
            counts[key] = 0
        level = c["source_level"]
        sources = [[n.id for n in graph0.nodes_at_level(level)],
                   [n.id for n in graph1.nodes_at_level(level)] if c["both_directions"] else []]
        if not sources[0] and not sources[1]:
            return []
        matrix = SimilarityMatrix(graph0, graph1, self._evaluator(image0, image1, graph0, graph1,
                                                                  timings),
                                  c["prune_threshold"], c["prune"])
        # Direction 0: rows are sources, columns targets; direction 1 the transpose.
        graphs = ((graph0, graph1), (graph1, graph0))

        def key(direction: int, s: int, t: int) -> tuple[int, int]:
            return (s, t) if direction == 0 else (t, s)

        t = time.perf_counter()
        matrix.request(key(d, s, j) for d in (0, 1) for s in sources[d]
                       for j in range(len(graphs[d][1])))
        timings["similarity"] += time.perf_counter() - t

        t = time.perf_counter()
        candidates = {}
        for d in (0, 1):
            target = graphs[d][1]
            edges = np.array(target.inclusion + target.adjacency, dtype=np.int64).reshape(-1, 2)
            boxes = target.boxes()
            iou = box_iou(boxes, boxes)
            weights = iou[edges[:, 0], edges[:, 1]]
            for s in sources[d]:
                sims = np.array([matrix[key(d, s, j)] for j in range(len(target))])
                labels = min_cut_labels(sims, edges, weights, c["smoothness"], self.solver)
                candidates[d, s] = np.flatnonzero(labels)
                counts["candidates"] += int(labels.sum())
        timings["graph_cut"] += time.perf_counter() - t

        t = time.perf_counter()
        matrix.request(key(d, u, r) for (d, s), hs in candidates.items()
                       for u, r in relation_pairs(*graphs[d], s, hs.tolist()))
        timings["similarity"] += time.perf_counter() - t

        t = time.perf_counter()
        found = []
        for (d, s), hs in candidates.items():
            got = self._best(d, s, hs, graphs[d], lambda u, r, d=d: matrix[key(d, u, r)])
            if got is not None:
                found.append(got)
        out = self._deduplicate(found)
        timings["energy"] += time.perf_counter() - t

        counts["sources"] = len(sources[0]) + len(sources[1])
        counts["similarity_evaluations"] = matrix.evaluations
        counts["similarity_pruned"] = matrix.skipped
        counts["similarity_requested"] = int(matrix.requested.sum())
        counts["matches"] = len(out)
        logger.debug("mesa: %d sources, %d candidates, %d matches; %d similarities computed, "
                     "%d pruned", counts["sources"], counts["candidates"], len(out),
                     matrix.evaluations, matrix.skipped)
        return out

    def _best(self, direction: int, src: int, candidates: np.ndarray,
              graphs: tuple[AreaGraph, AreaGraph], sim: Callable[[int, int], float]
              ) -> AreaMatch | None:
        """The fused match of one source, or None (no candidate, or energies too high)."""
        if len(candidates) == 0:
            return None
        source_graph, target_graph = graphs
        energies = np.array([global_energy(source_graph, target_graph, src, int(h), sim,
                                           self.conf["energy_weights"]) for h in candidates])
        pick = select_candidates(energies, self.conf["max_energy"], self.conf["energy_range"])
        if len(pick) == 0:
            return None
        box = fuse_boxes(target_graph.boxes()[candidates[pick]], energies[pick])
        src_box = source_graph.nodes[src].box
        score = float(np.clip(1.0 - energies.min(), 0.0, 1.0))
        if direction == 0:
            return AreaMatch(src_box, box, score, "0to1")
        return AreaMatch(box, src_box, score, "1to0")

    def _deduplicate(self, found: list[AreaMatch]) -> list[AreaMatch]:
        """Best score first; drop a pair whose two boxes both overlap a kept pair's at IoU > limit."""
        if not found:
            return []
        found = sorted(found, key=lambda m: -m.score)
        iou0 = box_iou(np.array([m.box0 for m in found]), np.array([m.box0 for m in found]))
        iou1 = box_iou(np.array([m.box1 for m in found]), np.array([m.box1 for m in found]))
        same = (iou0 > self.conf["dedup_iou"]) & (iou1 > self.conf["dedup_iou"])
        kept: list[int] = []
        for i in range(len(found)):
            if not same[i, kept].any():
                kept.append(i)
        return [found[i] for i in kept]

    # ------------------------------------------------------------ similarity
    def _evaluator(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph,
                   graph1: AreaGraph, timings: dict[str, float]
                   ) -> Callable[[np.ndarray], np.ndarray]:
        """The function computing ``Sim`` for a K x 2 array of (graph0 node, graph1 node)."""
        c = self.conf
        t = time.perf_counter()
        if c["similarity"] == "crops":
            crops0 = self.coarse.area_crop_features(image0, graph0.boxes())
            crops1 = self.coarse.area_crop_features(image1, graph1.boxes())
            timings["features"] += time.perf_counter() - t
            return lambda pairs: crop_similarities(
                crops0, crops1, pairs, c["temperature"], c["crop_min_confidence"],
                c["min_activity"], c["max_elements"])
        feats0 = self.coarse.image_features(image0)
        feats1 = self.coarse.image_features(image1)
        timings["features"] += time.perf_counter() - t
        t = time.perf_counter()
        m = self.coarse.match_images(feats0, feats1)
        inside0 = np.stack([points_in_box(m.points0, b) for b in graph0.boxes()], axis=1)
        inside1 = np.stack([points_in_box(m.points1, b) for b in graph1.boxes()], axis=1)
        timings["image_matching"] += time.perf_counter() - t
        return lambda pairs: image_similarities(inside0, inside1, pairs, c["min_support"],
                                                c["min_activity"])
