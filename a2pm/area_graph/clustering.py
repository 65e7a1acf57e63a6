"""Seeded k-means and the elbow rule that picks k (paper appendix, "Area Clustering").

The reference code's "elbow" takes the largest inertia drop, which nearly always
means k = 2.  Here the elbow is the candidate k whose point on the inertia curve
lies farthest below the chord joining the first and the last point (the
"kneedle" idea); the argmax does not depend on how the two axes are scaled.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["kmeans", "elbow_k", "inertia_curve", "cluster_points"]


def _kmeans_pp(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    n = len(points)
    chosen = [int(rng.integers(n))]
    d2 = ((points - points[chosen[0]]) ** 2).sum(1)
    for _ in range(1, k):
        cum = np.cumsum(d2)
        if cum[-1] <= 0:  # all remaining points coincide with a centre: any will do
            i = int(rng.integers(n))
        else:  # D^2 sampling
            i = min(int(np.searchsorted(cum, rng.random() * cum[-1], side="right")), n - 1)
        chosen.append(i)
        diff = points - points[i]
        np.minimum(d2, np.einsum("ij,ij->i", diff, diff), out=d2)
    return points[chosen].copy()


def _assign(points: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d2 = ((points[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.argmin(d2, axis=1), d2


def kmeans(points: np.ndarray, k: int, rng: np.random.Generator, restarts: int = 4,
           max_iter: int = 100) -> tuple[np.ndarray, float]:
    """Lloyd's k-means with k-means++ seeding; best of ``restarts`` runs.

    Returns ``(labels, inertia)``, labels renumbered in order of first
    appearance so that equal partitions give equal labels.
    """
    points = np.asarray(points, dtype=np.float64).reshape(len(points), -1)
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    if k == 1:
        return np.zeros(n, dtype=int), float(((points - points.mean(0)) ** 2).sum())
    if k == n:
        return np.arange(n), 0.0
    best_labels, best_inertia = None, np.inf
    for _ in range(max(1, restarts)):
        centres = _kmeans_pp(points, k, rng)
        labels = None
        for _ in range(max_iter):
            new, d2 = _assign(points, centres)
            counts = np.bincount(new, minlength=k)
            if not counts.all():  # an empty cluster takes the points farthest from theirs
                far = np.argsort(-d2[np.arange(n), new], kind="stable")
                for c, i in zip(np.flatnonzero(counts == 0), far):
                    new[i] = c
                counts = np.bincount(new, minlength=k)
            if labels is not None and np.array_equal(new, labels):
                break
            labels = new
            sums = np.zeros_like(centres)
            np.add.at(sums, labels, points)
            centres = sums / counts[:, None]
        inertia = float(((points - centres[labels]) ** 2).sum())
        if inertia < best_inertia - 1e-12:
            best_labels, best_inertia = labels, inertia
    _, first = np.unique(best_labels, return_index=True)
    remap = np.empty(k, dtype=int)
    remap[best_labels[np.sort(first)]] = np.arange(k)
    return remap[best_labels], best_inertia


def elbow_k(inertias: Sequence[float]) -> int:
    """The elbow of an inertia curve; ``inertias[i]`` belongs to k = i + 1.

    The chosen k maximises the distance below the chord from (1, I_1) to
    (n, I_n).  With fewer than three candidates, a flat curve, or no point
    below the chord there is no elbow and k = 1 (**choice**: one cluster, so
    the areas are fused rather than each expanded on its own).
    """
    y = np.asarray(inertias, dtype=np.float64)
    n = len(y)
    if n == 0:
        raise ValueError("no inertia values")
    if n < 3 or not np.all(np.isfinite(y)) or y[0] - y[-1] <= 1e-12 * max(abs(y[0]), 1.0):
        return 1
    x = np.arange(n, dtype=np.float64)
    chord = y[0] + (y[-1] - y[0]) * x / (n - 1)
    # Vertical gap below the chord, proportional to the perpendicular distance.
    gap = (chord - y) / (y[0] - y[-1])
    i = int(np.argmax(gap))
    return i + 1 if gap[i] > 1e-9 else 1


def inertia_curve(points: np.ndarray, seed: int, restarts: int = 4, max_iter: int = 100
                  ) -> tuple[list[np.ndarray], np.ndarray]:
    """Labels and inertia for every k in 1..n, made non-increasing in k.

    k-means can land in a worse local optimum for a larger k than for a
    smaller one; the curve handed to the elbow is the running minimum so that
    it is monotone (the labels of each k are its own run's).
    """
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    labels, inertias = [], []
    for k in range(1, len(points) + 1):
        lab, inertia = kmeans(points, k, rng, restarts, max_iter)
        labels.append(lab)
        inertias.append(inertia)
    return labels, np.minimum.accumulate(np.asarray(inertias))


def cluster_points(points: np.ndarray, seed: int = 0, restarts: int = 4,
                   max_iter: int = 100) -> np.ndarray:
    """Cluster labels for ``points`` (``N x 2``) with k chosen by :func:`elbow_k`."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    labels, inertias = inertia_curve(points, seed, restarts, max_iter)
    return labels[elbow_k(inertias) - 1]
