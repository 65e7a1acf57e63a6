"""Levels and link prediction (SPEC section 3, paper Eq. "lp")."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .boxes import box_sizes, intersection_areas

__all__ = ["size_levels", "overlap_ratios", "classify_links"]

# Sizes computed in floating point land a hair below a threshold they were built
# to meet exactly (an expansion to s^2); this tolerance keeps them on their level.
_LEVEL_RTOL = 1e-9


def size_levels(sizes: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """Level ``i`` with ``TL_i <= size < TL_{i+1}``; -1 below ``TL_0``."""
    sizes = np.asarray(sizes, dtype=np.float64) * (1 + _LEVEL_RTOL)
    return np.searchsorted(np.asarray(thresholds, dtype=np.float64), sizes, side="right") - 1


def overlap_ratios(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """delta = overlap(a_i, b_j) / min(size_i, size_j), ``len(a) x len(b)``."""
    inter = intersection_areas(a, b)
    smaller = np.minimum(box_sizes(a)[:, None], box_sizes(b)[None, :])
    return inter / smaller


def classify_links(a: np.ndarray, b: np.ndarray, delta_low: float, delta_high: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge masks between boxes ``a`` (rows) and ``b`` (columns).

    Returns ``(a_in_b, b_in_a, adjacent)``: inclusion of the smaller in the larger
    where delta >= delta_high, adjacency where delta_low < delta < delta_high.
    Two boxes of equal size with delta >= delta_high (neither is the larger one)
    are adjacent **(choice: an inclusion edge always points to a larger box)**.
    """
    delta = overlap_ratios(a, b)
    sa = box_sizes(a)[:, None]
    sb = box_sizes(b)[None, :]
    high = delta >= delta_high
    same = np.isclose(sa, sb, rtol=1e-12, atol=0.0)
    a_in_b = high & (sa < sb) & ~same
    b_in_a = high & (sb < sa) & ~same
    adjacent = ((delta > delta_low) & (delta < delta_high)) | (high & same)
    return a_in_b, b_in_a, adjacent
