"""Area pairs as the fusion sees them: parsing, clipping, inside tests, union area.

A box is ``(x0, y0, x1, y1)`` in pixels of its image, x right, y down, ``x1``/``y1``
exclusive: the box ``(0, 0, W, H)`` is the whole image.  Points are pixel-centre
coordinates (the centre of the top-left pixel is ``(0, 0)``), so a box covers the
points ``x0 - 0.5 <= x <= x1 - 0.5`` (and likewise in y), as ``Matches.inside`` does.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..errors import InputError

__all__ = ["parse_area_pairs", "clip_box", "points_inside", "union_area", "occupancy"]


def _box(value: Any, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{field} must be 4 numbers (x0, y0, x1, y1), got {value!r}",
                         field=field) from None
    if arr.shape != (4,):
        raise InputError(f"{field} must be 4 numbers (x0, y0, x1, y1), got {arr.size}", field=field)
    return arr


def parse_area_pairs(area_pairs: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """Normalise area pairs to a list of ``(box0, box1)`` float64 arrays of 4.

    Accepted: None or an empty sequence (no pairs); objects with ``.box0`` and
    ``.box1`` (such as ``AreaMatch``); ``(box0, box1)`` pairs; an ``N x 2 x 4`` or
    ``N x 8`` array.  Malformed entries raise :class:`InputError`; degenerate boxes
    (empty, non-finite) are returned as they are and skipped later.
    """
    if area_pairs is None:
        return []
    if isinstance(area_pairs, np.ndarray):
        if area_pairs.size == 0:
            return []
        if area_pairs.ndim == 2 and area_pairs.shape[1] == 8:
            area_pairs = area_pairs.reshape(-1, 2, 4)
        if area_pairs.ndim != 3 or area_pairs.shape[1:] != (2, 4):
            raise InputError(f"area_pairs must be N x 2 x 4 or N x 8, got shape {area_pairs.shape}",
                             field="area_pairs")
    out = []
    for i, pair in enumerate(area_pairs):
        if hasattr(pair, "box0") and hasattr(pair, "box1"):
            b0, b1 = pair.box0, pair.box1
        else:
            try:
                b0, b1 = pair
            except (TypeError, ValueError):
                raise InputError(f"area_pairs[{i}] must have .box0/.box1 or be a (box0, box1) pair",
                                 field="area_pairs") from None
        out.append((_box(b0, f"area_pairs[{i}].box0"), _box(b1, f"area_pairs[{i}].box1")))
    return out


def clip_box(box: np.ndarray, width: int, height: int) -> np.ndarray | None:
    """``box`` clipped to the image, or None when less than one pixel wide or high remains."""
    box = np.asarray(box, dtype=np.float64)
    if not np.isfinite(box).all():
        return None
    out = np.array([max(box[0], 0.0), max(box[1], 0.0), min(box[2], width), min(box[3], height)])
    if out[2] - out[0] < 1.0 or out[3] - out[1] < 1.0:
        return None
    return out


def points_inside(points: np.ndarray, box) -> np.ndarray:
    """Boolean mask of the pixel-centre ``points`` (N x 2) that lie in ``box``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x0, y0, x1, y1 = (float(v) for v in box)
    return ((p[:, 0] >= x0 - 0.5) & (p[:, 0] <= x1 - 0.5)
            & (p[:, 1] >= y0 - 0.5) & (p[:, 1] <= y1 - 0.5))


def union_area(boxes: Sequence) -> float:
    """Exact area of the union of boxes (coordinate compression: a grid of 2n x 2n cells)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
    if len(boxes) == 0:
        return 0.0
    xs, ys = np.unique(boxes[:, [0, 2]]), np.unique(boxes[:, [1, 3]])
    cover = np.zeros((len(ys) - 1, len(xs) - 1), dtype=bool)
    i0, i1 = np.searchsorted(xs, boxes[:, 0]), np.searchsorted(xs, boxes[:, 2])
    j0, j1 = np.searchsorted(ys, boxes[:, 1]), np.searchsorted(ys, boxes[:, 3])
    for a, b, c, d in zip(j0, j1, i0, i1):
        cover[a:b, c:d] = True
    return float((cover * np.outer(np.diff(ys), np.diff(xs))).sum())


def occupancy(boxes: Sequence, width: int, height: int) -> float:
    """Share of the image ``width x height`` covered by the union of ``boxes`` (clipped to it)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    clipped = np.stack([np.clip(boxes[:, 0], 0, width), np.clip(boxes[:, 1], 0, height),
                        np.clip(boxes[:, 2], 0, width), np.clip(boxes[:, 3], 0, height)], axis=1)
    return union_area(clipped) / float(width * height)
