"""Masks to boxes, box IoU, box NMS and box recall (numpy and OpenCV only).

Boxes are ``(N, 4)`` float arrays ``x0, y0, x1, y1`` in pixels, x1/y1 exclusive.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["component_boxes", "box_iou", "box_nms", "box_recall", "scale_boxes"]


def component_boxes(mask: np.ndarray, min_area: float, scale: tuple[float, float] = (1.0, 1.0),
                    ) -> np.ndarray:
    """Boxes of the 8-connected components of a binary mask.

    ``min_area`` is in pixels of the mask grid after ``scale`` (a component of ``n``
    mask cells covers ``n * sx * sy`` pixels); components under it are dropped
    (SPEC section 2, reference code: 900 px^2 at 640x480).  ``scale`` maps mask
    cells to pixels, so that a mask decoded on a coarse grid gives pixel boxes.
    """
    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    if mask.ndim != 2 or mask.size == 0 or not mask.any():
        return np.zeros((0, 4))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    stats = stats[1:n].astype(np.float64)
    sx, sy = float(scale[0]), float(scale[1])
    keep = stats[:, cv2.CC_STAT_AREA] * sx * sy >= min_area
    stats = stats[keep]
    x0 = stats[:, cv2.CC_STAT_LEFT]
    y0 = stats[:, cv2.CC_STAT_TOP]
    x1 = x0 + stats[:, cv2.CC_STAT_WIDTH]
    y1 = y0 + stats[:, cv2.CC_STAT_HEIGHT]
    return np.stack([x0 * sx, y0 * sy, x1 * sx, y1 * sy], axis=1)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of two box sets, shape ``(len(a), len(b))``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = np.clip(rb - lt, 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def box_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Indices of the boxes kept by greedy NMS, best score first (ties: lower index)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    iou = box_iou(boxes[order], boxes[order])
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(order[i])
        suppressed |= iou[i] > iou_threshold
    return np.asarray(keep, dtype=np.int64)


def box_recall(reference: np.ndarray, found: np.ndarray, iou_threshold: float = 0.7) -> float:
    """Share of ``reference`` boxes matched by some box of ``found`` at IoU >= threshold.

    An empty reference counts as fully recalled (1.0).
    """
    reference = np.asarray(reference, dtype=np.float64).reshape(-1, 4)
    if len(reference) == 0:
        return 1.0
    found = np.asarray(found, dtype=np.float64).reshape(-1, 4)
    if len(found) == 0:
        return 0.0
    return float((box_iou(reference, found).max(axis=1) >= iou_threshold).mean())


def scale_boxes(boxes: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Multiply x coordinates by ``sx`` and y coordinates by ``sy``."""
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4) * np.array([sx, sy, sx, sy])
