"""Box geometry: sizes, centres, overlaps, fusion, expansion, frame conversion.

A box is ``(x0, y0, x1, y1)`` in pixels, x right, y down, ``x1``/``y1``
exclusive; arrays of boxes are ``N x 4`` float64.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "box_sizes",
    "box_centres",
    "aspect_ratios",
    "union_box",
    "intersection_areas",
    "mean_corner_distances",
    "expand_box",
    "fit_inside",
    "scale_boxes",
]


def box_sizes(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def box_centres(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)


def aspect_ratios(boxes: np.ndarray) -> np.ndarray:
    """``max(W/H, H/W)`` of each box (>= 1)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    return np.maximum(w / h, h / w)


def union_box(boxes: np.ndarray) -> np.ndarray:
    """The outer bounding box of all ``boxes`` (area fusion, paper appendix Fig. "ao" (a))."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.array([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()])


def intersection_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``len(a) x len(b)`` overlap sizes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    w = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    h = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    return np.clip(w, 0, None) * np.clip(h, 0, None)


def mean_corner_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``len(a) x len(b)`` mean distance between corresponding corners."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    d = a[:, None, :] - b[None, :, :]  # dx0, dy0, dx1, dy1
    corners = [(0, 1), (2, 1), (0, 3), (2, 3)]
    return sum(np.hypot(d[..., i], d[..., j]) for i, j in corners) / 4.0


def fit_inside(box: np.ndarray, width: float, height: float) -> np.ndarray:
    """Move ``box`` (keeping its size) so it lies in the image; clip only what is larger."""
    out = np.asarray(box, dtype=np.float64).copy()
    for lo, hi, limit in ((0, 2, width), (1, 3, height)):
        length = out[hi] - out[lo]
        if length >= limit:
            out[lo], out[hi] = 0.0, float(limit)
        else:
            start = min(max(out[lo], 0.0), limit - length)
            out[lo], out[hi] = start, start + length
    return out


def expand_box(box: np.ndarray, s: float, width: float, height: float) -> np.ndarray:
    """Expand ``box`` to the size ``s^2`` (paper appendix, "Area Fusion and Expansion").

    If W < s and H < s, W = H = s; else if W >= s, H = s^2 / W; else W = s^2 / H.
    The centre is kept, then moved so the box fits in the image (clipped only
    where it is larger than the image).  A box already of size >= s^2 is only
    fitted.  The result always contains the input box when the input lies in
    the image.
    """
    box = np.asarray(box, dtype=np.float64)
    w, h = box[2] - box[0], box[3] - box[1]
    if w * h < s * s:
        if w < s and h < s:
            w = h = s
        elif w >= s:
            h = s * s / w
        else:
            w = s * s / h
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return fit_inside(np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]), width, height)


def scale_boxes(boxes: np.ndarray, sx: float, sy: float) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return boxes * np.array([sx, sy, sx, sy])
