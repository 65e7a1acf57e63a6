"""Step 3: one keypoint set per image, merged across all of its pairs.

A point matcher whose keypoints differ from pair to pair (area crops, XFeat*)
would give every pair its own keypoints, and COLMAP could never chain them into
tracks.  Every point an image has in any of its pairs is rounded to a grid of
``grid_px`` pixels *at the matching resolution* (``size``: the image's longer
side), points in one cell become one keypoint (at their mean), and each pair's
matches are re-indexed onto those keypoints.  Within a pair a keypoint is then
matched at most once: the model's inliers first, then the more confident match.
A detector-based matcher (XFeat, ALIKED, SIFT) finds the same keypoints of an
image in every pair, so the merge changes nothing but the indexing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError
from ._io import PairRecord

__all__ = ["default_conf", "MergedPair", "Merged", "main", "one_to_one"]

default_conf = {
    # choice: 1 px at the matching resolution, the example; half of it is the worst
    # shift of a merged point, below the two-view models' 0.5-1 px inlier thresholds
    "grid_px": 1.0,
}


@dataclass(frozen=True)
class MergedPair:
    """A pair's matches as keypoint indices: ``matches`` M x 2 (into ``name0``'s and
    ``name1``'s keypoints), ``scores`` M, ``inliers`` M (the two-view model's)."""

    matches: np.ndarray
    scores: np.ndarray
    inliers: np.ndarray


@dataclass(frozen=True)
class Merged:
    """``keypoints[name]``: K x 2 float64 pixels of the original image; ``observations[name]``:
    how many pair matches landed on each keypoint; ``pairs[(name0, name1)]``: MergedPair."""

    keypoints: Mapping[str, np.ndarray]
    observations: Mapping[str, np.ndarray]
    pairs: Mapping[tuple[str, str], MergedPair]


def one_to_one(k0: np.ndarray, k1: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """Indices of matches kept so that no keypoint of either side is matched twice,
    the match of highest ``priority`` winning; the same keypoint pair given twice counts
    once.  Returned sorted."""
    order = np.argsort(-priority, kind="stable")
    _, first0 = np.unique(k0[order], return_index=True)
    keep = order[np.sort(first0)]
    _, first1 = np.unique(k1[keep], return_index=True)
    return np.sort(keep[first1])


def _cells(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (cell means) and each point's keypoint index."""
    if len(points) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    if cell <= 0:  # no grid: only identical coordinates merge
        keys = points
    else:
        keys = np.floor(points / cell + 0.5).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    counts = np.bincount(inverse, minlength=n).astype(np.float64)
    means = np.stack([np.bincount(inverse, points[:, d], minlength=n) / counts for d in (0, 1)], 1)
    return means, inverse


def main(conf: Mapping | None, records: Sequence[PairRecord],
         scales: Mapping[str, float]) -> Merged:
    """Merge the keypoints of ``records``; ``scales[name]``: matching size / the image's
    longer side (so that the grid is ``grid_px`` pixels at the matching resolution)."""
    conf = merge_conf(default_conf, conf, owner="sfm merge")
    if conf["grid_px"] < 0:
        raise ConfigError(f"grid_px must be >= 0, got {conf['grid_px']}", field="grid_px")
    # every (record, side) contributes its points to that image's pool
    pools: dict[str, list[np.ndarray]] = {}
    slots: list[tuple[tuple[str, int], tuple[str, int]]] = []
    for rec in records:
        ends = []
        for name, pts in ((rec.name0, rec.points0), (rec.name1, rec.points1)):
            pool = pools.setdefault(name, [])
            ends.append((name, len(pool)))
            pool.append(np.asarray(pts, dtype=np.float64).reshape(-1, 2))
        slots.append((ends[0], ends[1]))
    keypoints, observations, index = {}, {}, {}
    for name, pool in pools.items():
        points = np.concatenate(pool) if pool else np.zeros((0, 2))
        kps, inverse = _cells(points, conf["grid_px"] / scales[name])
        keypoints[name] = kps
        observations[name] = np.bincount(inverse, minlength=len(kps))
        bounds = np.cumsum([0] + [len(p) for p in pool])
        index[name] = [inverse[bounds[i]:bounds[i + 1]] for i in range(len(pool))]
    pairs = {}
    for rec, ((n0, s0), (n1, s1)) in zip(records, slots):
        k0, k1 = index[n0][s0], index[n1][s1]
        inl = np.asarray(rec.inliers, dtype=bool).reshape(-1)
        conf_ = np.asarray(rec.confidence, dtype=np.float64).reshape(-1)
        keep = one_to_one(k0, k1, inl * 2.0 + np.clip(conf_, 0, 1)) if len(k0) else np.zeros(0, int)
        pairs[(rec.name0, rec.name1)] = MergedPair(
            np.stack([k0[keep], k1[keep]], axis=1).astype(np.int64).reshape(-1, 2),
            conf_[keep], inl[keep])
    return Merged(keypoints, observations, pairs)
