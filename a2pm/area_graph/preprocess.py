"""Area pre-processing (SPEC section 3): screening, fusion, near-duplicate removal.

All thresholds apply in the 640x480 frame the graph is built in.
"""

from __future__ import annotations

import logging

import numpy as np

from .boxes import aspect_ratios, box_centres, box_sizes, mean_corner_distances, union_box

__all__ = ["screened_out", "fuse_screened", "remove_duplicates", "preprocess_boxes"]

logger = logging.getLogger(__name__)


def screened_out(boxes: np.ndarray, min_size: float, max_aspect: float) -> np.ndarray:
    """Mask of the areas with size W*H < T_s or aspect max(W/H, H/W) > T_r."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return (box_sizes(boxes) < min_size) | (aspect_ratios(boxes) > max_aspect)


def fuse_screened(boxes: np.ndarray, min_size: float, max_aspect: float) -> np.ndarray:
    """Fuse every screened area into its nearest candidate until none is screened out.

    Each round, every screened area is fused (outer box) with the candidate (an
    area that passed) whose centre is nearest to its own, centres taken at the
    start of the round; then all areas are screened again.  When no area passes,
    the smallest screened area is fused with its nearest other area **(choice:
    the paper does not say; this keeps the areas' content)**.  A lone area that
    stays screened is dropped.  Every round removes at least one area, so this
    ends.  Order of the result: the surviving areas in input order.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).copy()
    while len(boxes):
        bad = screened_out(boxes, min_size, max_aspect)
        if not bad.any():
            break
        centres = box_centres(boxes)
        if bad.all():
            if len(boxes) == 1:
                logger.debug("dropping a lone screened area %s", boxes[0])
                return boxes[:0]
            i = int(np.argmin(box_sizes(boxes)))
            dist = np.hypot(*(centres - centres[i]).T)
            dist[i] = np.inf
            j = int(np.argmin(dist))
            boxes[j] = union_box(boxes[[i, j]])
            boxes = np.delete(boxes, i, axis=0)
            continue
        cand = np.flatnonzero(~bad)
        for i in np.flatnonzero(bad):
            dist = np.hypot(*(centres[cand] - centres[i]).T)
            j = cand[int(np.argmin(dist))]
            boxes[j] = union_box(boxes[[i, j]])
        boxes = boxes[~bad]
    return boxes


def remove_duplicates(boxes: np.ndarray, max_corner_distance: float) -> np.ndarray:
    """Drop near-duplicates: mean corner distance < ``max_corner_distance`` (reference code).

    The larger box of a duplicate pair is kept **(choice: it covers both)**, the
    earlier one on equal sizes; survivors keep their input order.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if len(boxes) < 2 or max_corner_distance <= 0:
        return boxes
    dist = mean_corner_distances(boxes, boxes)
    order = np.argsort(-box_sizes(boxes), kind="stable")
    kept: list[int] = []
    for i in order:
        if not kept or dist[i, kept].min() >= max_corner_distance:
            kept.append(int(i))
    return boxes[np.sort(kept)]


def preprocess_boxes(boxes: np.ndarray, min_size: float, max_aspect: float,
                     max_corner_distance: float, frame: tuple[float, float]) -> np.ndarray:
    """Screening and fusion, then near-duplicate removal.

    An area that is a near-duplicate of the whole image (the root) is dropped
    too **(choice: the root already is that area; keeping both would give an
    inclusion edge between two boxes of the same size)**.
    """
    fused = fuse_screened(boxes, min_size, max_aspect)
    kept = remove_duplicates(fused, max_corner_distance)
    whole = np.array([[0.0, 0.0, float(frame[0]), float(frame[1])]])
    if len(kept):
        kept = kept[mean_corner_distances(kept, whole)[:, 0] >= max(max_corner_distance, 1e-9)]
    return kept
