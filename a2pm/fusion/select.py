"""Which area pairs get point-matched: the best-scored, without near-duplicates, at most N.

Point matching an area crop costs about as much as matching the whole image at the
same input size (a 640x640 crop has 1.3x the pixels of a 640x480 image), so the
number of crops decides the pipeline's cost.  DMESA finds 10-20 area pairs on a
640x480 pair, many of them nested or overlapping (both directions, several graph
levels).  Greedy selection: best score first, a pair is skipped when either of its
boxes overlaps (intersection over the smaller box) more than ``overlap`` with
the same side of a pair already taken, and selection stops at ``max_areas``.

Before that, :func:`support_screen` drops the proposals the whole-image matches speak
against (``min_support``): a pair whose boxes show different things sends the matches that
leave box0 elsewhere.  Indoor, DMESA + xfeat_lighterglue@640, 40 pairs: 0.54 of the raw
proposals are right, 0.88 of those passing (support >= 0.5 and at least 3 matches joining
the boxes); on the first 20 pairs 98 % of the right ones passed (issue 11's note).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .boxes import parse_area_pairs, points_inside

__all__ = ["select_area_pairs", "containment", "match_support", "support_counts",
           "support_from_counts", "support_screen"]


def containment(boxes: np.ndarray) -> np.ndarray:
    """N x N: the intersection of boxes i and j over the smaller of the two areas (1 when one
    holds the other; IoU would call a small box inside a large one a weak overlap)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    wh = np.clip(np.minimum(b[:, None, 2:], b[None, :, 2:]) - np.maximum(b[:, None, :2], b[None, :, :2]),
                 0, None)
    smaller = np.minimum(area[:, None], area[None, :])
    return np.where(smaller > 0, wh[..., 0] * wh[..., 1] / np.where(smaller > 0, smaller, 1), 0.0)


def support_counts(area_pairs: Any, global_matches) -> np.ndarray:
    """N x 3 per area pair: ``(both, in0, in1)`` of the whole-image matches, where ``in0``
    counts those whose image-0 point lies in box0, ``in1`` those whose image-1 point lies in
    box1 and ``both`` those doing both."""
    parsed = parse_area_pairs([] if area_pairs is None else list(area_pairs))
    out = np.zeros((len(parsed), 3), dtype=np.int64)
    if global_matches is None or len(global_matches) == 0:
        return out
    for i, (b0, b1) in enumerate(parsed):
        in0 = points_inside(global_matches.points0, b0)
        in1 = points_inside(global_matches.points1, b1)
        out[i] = ((in0 & in1).sum(), in0.sum(), in1.sum())
    return out


def support_from_counts(counts: np.ndarray) -> np.ndarray:
    """``(both + 1) / (max(in0, in1) + 2)`` per row of :func:`support_counts`.  About 1 when
    what leaves box0 arrives in box1 (and back); about 0 for boxes on different things; 0.5
    without evidence (no match in either box)."""
    c = np.asarray(counts).reshape(-1, 3).astype(np.float64)
    return (c[:, 0] + 1.0) / (np.maximum(c[:, 1], c[:, 2]) + 2.0)


def match_support(area_pairs: Any, global_matches) -> np.ndarray:
    """Per area pair, how far the whole-image matches agree with it
    (:func:`support_from_counts` of :func:`support_counts`)."""
    return support_from_counts(support_counts(area_pairs, global_matches))


def support_screen(counts: np.ndarray, min_support: float | None, min_joining: int) -> np.ndarray:
    """Boolean mask of the area pairs that pass: support >= ``min_support`` and at least
    ``min_joining`` whole-image matches joining the two boxes (``both``).  ``min_support``
    None: every pair passes."""
    c = np.asarray(counts).reshape(-1, 3)
    if min_support is None:
        return np.ones(len(c), dtype=bool)
    return (support_from_counts(c) >= min_support) & (c[:, 0] >= min_joining)


def select_area_pairs(area_pairs: Any, max_areas: int | None, overlap: float,
                      support: np.ndarray | None = None) -> list[int]:
    """Indices (in input order) of the pairs to match.  ``area_pairs``: what
    :func:`~a2pm.fusion.boxes.parse_area_pairs` accepts; a pair's score is its ``.score``
    when it has one (else 1, input order breaks ties), times ``support[i]`` when given
    (:func:`match_support`).  ``max_areas`` None: no cap."""
    items = [] if area_pairs is None else list(area_pairs)
    parsed = parse_area_pairs(items)
    if not parsed:
        return []
    scores = np.array([float(getattr(p, "score", 1.0)) for p in items])
    if support is not None:
        scores = scores * np.asarray(support, dtype=np.float64)
    boxes0 = np.array([b0 for b0, _ in parsed])
    boxes1 = np.array([b1 for _, b1 in parsed])
    over0, over1 = containment(boxes0), containment(boxes1)
    taken: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if max_areas is not None and len(taken) >= max_areas:
            break
        if taken and (over0[i, taken].max() > overlap or over1[i, taken].max() > overlap):
            continue
        taken.append(int(i))
    return sorted(taken)
