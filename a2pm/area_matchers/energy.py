"""MESA's bidirectional global matching energy and the fusion of candidate areas (SPEC 4).

For a source node ``src`` of the source graph and a candidate ``h`` of the
target graph (``sim(a, b)``: similarity of source node ``a`` and target node ``b``)::

    E_G(h) = (mu E_self + alpha E_parent + beta E_children + gamma E_neighbour)
             / (mu + alpha + beta + gamma)
    E_self      = 1 - sim(src, h)
    E_parent    = min over u in parents(src), r in parents(h) of 1 - sim(u, r)
    E_children  = the same over children, E_neighbour over adjacency neighbours

A relation missing on either side contributes 1.  ``mu`` weighs E_self (the
reference code forgets it; SPEC 4 says not to repeat that).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from ..area_graph import AreaGraph

__all__ = ["RELATIONS", "relation_pairs", "global_energy", "select_candidates", "fuse_boxes"]

#: the relation of each term, in the order of the weights [mu, alpha, beta, gamma]
RELATIONS = ("self", "parents", "children", "neighbours")


def _related(graph: AreaGraph, node: int, relation: str) -> tuple[int, ...]:
    if relation == "self":
        return (node,)
    return getattr(graph, relation)(node)


def relation_pairs(source_graph: AreaGraph, target_graph: AreaGraph, src: int,
                   candidates: Sequence[int]) -> set[tuple[int, int]]:
    """Every (source node, target node) pair whose similarity E_G needs."""
    out: set[tuple[int, int]] = set()
    for relation in RELATIONS:
        mine = _related(source_graph, src, relation)
        for h in candidates:
            out.update((u, r) for u in mine for r in _related(target_graph, h, relation))
    return out


def global_energy(source_graph: AreaGraph, target_graph: AreaGraph, src: int, h: int,
                  sim: Callable[[int, int], float], weights: Sequence[float]) -> float:
    """E_G of candidate ``h`` for source ``src``; ``weights`` = [mu, alpha, beta, gamma]."""
    terms = []
    for relation in RELATIONS:
        mine = _related(source_graph, src, relation)
        theirs = _related(target_graph, h, relation)
        terms.append(min((1.0 - sim(u, r) for u in mine for r in theirs), default=1.0))
    w = np.asarray(weights, dtype=np.float64)
    return float(np.dot(w, terms) / w.sum())


def select_candidates(energies: Sequence[float], max_energy: float, energy_range: float
                      ) -> np.ndarray:
    """Indices of the candidates to fuse: none when the lowest energy exceeds
    ``max_energy`` (T_Emax), else all within ``energy_range`` (T_Er) of it."""
    e = np.asarray(energies, dtype=np.float64)
    if len(e) == 0 or e.min() > max_energy:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(e - e.min() <= energy_range)


def fuse_boxes(boxes: np.ndarray, energies: np.ndarray) -> tuple[float, float, float, float]:
    """The boxes' corners averaged with weights 1 - E_G (equal weights if all are 0)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    w = np.clip(1.0 - np.asarray(energies, dtype=np.float64), 0.0, None)
    if w.sum() <= 0:
        w = np.ones(len(b))
    return tuple(float(v) for v in (w[:, None] * b).sum(axis=0) / w.sum())
