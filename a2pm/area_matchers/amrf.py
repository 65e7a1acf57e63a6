"""MESA's Area Markov Random Field and its exact minimisation by a minimum cut (SPEC 4).

Binary labels ``x_j`` on the nodes of the target graph (1: the node matches the
source area), energy

    E(x) = sum_j |x_j - S_j| + lambda * sum_{(j, k) in edges} w_jk [x_j != x_k],

``w_jk`` = IoU of the two areas over the inclusion and adjacency edges.  The
energy is submodular (non-negative Potts weights), so a minimum s-t cut gives
an exact minimiser: the source side is label 1, a node on the sink side cuts
its source link (capacity ``S_j``, the cost of label 0), a node on the source
side its sink link (capacity ``1 - S_j``), and a cut edge costs ``lambda w``.

Solvers
    ``"pymaxflow"``: PyMaxflow (Boykov-Kolmogorov).  PyMaxflow is GPL-licensed
    and wraps Kolmogorov's maxflow code, so it is imported only when asked for.
    ``"builtin"``: Edmonds-Karp augmenting paths on a dense capacity matrix,
    this module's own code (the graphs have a few dozen nodes).  Both are exact;
    where several labellings share the minimum energy they may return different
    ones.  ``"auto"``: PyMaxflow when it is installed, else the built-in one.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache

import numpy as np

from ..errors import ConfigError

__all__ = ["SOLVERS", "amrf_energy", "min_cut_labels", "resolve_solver"]

SOLVERS = ("auto", "pymaxflow", "builtin")


@lru_cache(maxsize=1)
def _has_pymaxflow() -> bool:
    try:
        import maxflow  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_solver(name: str) -> str:
    """The solver ``name`` stands for; an error when it is unknown or not installed."""
    if name not in SOLVERS:
        raise ConfigError(f"unknown min-cut solver {name!r}; allowed: {', '.join(SOLVERS)}",
                          field="min_cut")
    if name == "auto":
        return "pymaxflow" if _has_pymaxflow() else "builtin"
    if name == "pymaxflow" and not _has_pymaxflow():
        raise ConfigError("min_cut='pymaxflow' needs the PyMaxflow package "
                          "(pip install PyMaxflow); 'builtin' needs nothing", field="min_cut")
    return name


def amrf_energy(labels: np.ndarray, sims: np.ndarray, edges: np.ndarray, weights: np.ndarray,
                lam: float) -> float:
    """E(x) of a labelling (bool or 0/1 per node)."""
    x = np.asarray(labels, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    unary = np.abs(x - np.asarray(sims, dtype=np.float64)).sum()
    pair = (np.asarray(weights, dtype=np.float64) * (x[e[:, 0]] != x[e[:, 1]])).sum()
    return float(unary + lam * pair)


def min_cut_labels(sims: np.ndarray, edges: np.ndarray, weights: np.ndarray, lam: float,
                   solver: str = "auto") -> np.ndarray:
    """The labelling (bool per node) of minimum AMRF energy.

    ``sims``: S_j in [0, 1] per node; ``edges``: E x 2 node indices (undirected);
    ``weights``: E non-negative edge weights (IoU); ``lam``: lambda >= 0.
    """
    s = np.clip(np.asarray(sims, dtype=np.float64).reshape(-1), 0.0, 1.0)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    w = lam * np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != len(e):
        raise ValueError("one weight per edge")
    if np.any(w < 0) or np.any(e < 0) or np.any(e >= len(s)):
        raise ValueError("edges must index nodes and weights must be non-negative")
    if len(s) == 0:
        return np.zeros(0, dtype=bool)
    if resolve_solver(solver) == "pymaxflow":
        return _pymaxflow(s, e, w)
    return _edmonds_karp(s, e, w)


def _pymaxflow(s: np.ndarray, e: np.ndarray, w: np.ndarray) -> np.ndarray:
    import maxflow

    g = maxflow.Graph[float](len(s), max(len(e), 1))
    g.add_nodes(len(s))
    for j, sj in enumerate(s):
        g.add_tedge(j, sj, 1.0 - sj)  # (source link: cost of label 0, sink link: of label 1)
    for (a, b), wab in zip(e, w):
        if a != b and wab > 0:
            g.add_edge(int(a), int(b), float(wab), float(wab))
    g.maxflow()
    return np.array([g.get_segment(j) == 0 for j in range(len(s))], dtype=bool)


def _edmonds_karp(s: np.ndarray, e: np.ndarray, w: np.ndarray) -> np.ndarray:
    n = len(s)
    src, snk = n, n + 1
    cap = np.zeros((n + 2, n + 2))
    cap[src, :n] = s
    cap[:n, snk] = 1.0 - s
    for (a, b), wab in zip(e, w):
        if a != b:
            cap[a, b] += wab
            cap[b, a] += wab
    eps = 1e-12
    while True:
        parent = np.full(n + 2, -1)
        parent[src] = src
        queue = deque([src])
        while queue and parent[snk] < 0:
            u = queue.popleft()
            for v in np.flatnonzero((cap[u] > eps) & (parent < 0)):
                parent[v] = u
                queue.append(v)
        if parent[snk] < 0:
            break
        path, v = [], snk
        while v != src:
            path.append((parent[v], v))
            v = parent[v]
        flow = min(cap[u, v] for u, v in path)
        for u, v in path:
            cap[u, v] -= flow
            cap[v, u] += flow
    # the source side of the minimum cut: nodes still reachable from the source
    return parent[:n] >= 0
