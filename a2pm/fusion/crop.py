"""Crop E -> C (SPEC 6): an area expanded to the PM's aspect, cut from the original, resized.

The map back is exact under the pixel-centre convention of ``cv2.resize``: a pixel
``u'`` of the resized crop samples the window at ``(u' + 0.5) / s - 0.5``, so a point
``p'`` of the crop is the full-image point ``p' * scale + offset`` with
``scale = 1 / s`` and ``offset = 0.5 * scale - 0.5 + window origin`` (per axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["Crop", "CropGeometry", "expand_box_to_aspect", "crop_window", "crop_geometry",
           "crop_area", "pm_input_size"]


@dataclass(frozen=True)
class Crop:
    """One area crop handed to the point matcher.

    ``image``: the PM input, ``out_h x out_w`` (x3 for RGB); ``box``: the area box it was
    made for; ``expanded``: the box after the 1.2x scaling, the aspect expansion and the
    move into the image (float); ``window``: the integer pixels cut from the original,
    ``(x0, y0, x1, y1)`` exclusive; ``scale``, ``offset``: ``(sx, sy)``, ``(ox, oy)`` with
    ``full = crop * scale + offset``; ``content``: ``(w, h)`` of the resized window inside
    ``image`` (smaller than the image only when ``fit="pad"``).  A crop matched on its
    image's shared features (:mod:`a2pm.fusion.shared`) has no pixels of its own:
    ``image`` is None and ``content`` is the window's size at the pyramid level it took.
    """

    image: np.ndarray | None
    box: tuple[float, float, float, float]
    expanded: tuple[float, float, float, float]
    window: tuple[int, int, int, int]
    scale: tuple[float, float]
    offset: tuple[float, float]
    content: tuple[int, int]

    @property
    def pixels(self) -> int:
        """The point matcher's input pixels for this crop (its image's, or its content's)."""
        if self.image is not None:
            return int(self.image.shape[0] * self.image.shape[1])
        return int(self.content[0] * self.content[1])

    def to_full(self, points: np.ndarray) -> np.ndarray:
        """Crop pixel coordinates (N x 2) -> full-image pixel coordinates."""
        return np.asarray(points, dtype=np.float64) * np.asarray(self.scale) + np.asarray(self.offset)

    def to_crop(self, points: np.ndarray) -> np.ndarray:
        """Full-image pixel coordinates (N x 2) -> crop pixel coordinates."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.offset)) / np.asarray(self.scale)


def pm_input_size(size: int, aspect_ratio: float = 1.0) -> tuple[int, int]:
    """``(width, height)`` of the PM input: ``size`` wide, ``size / aspect_ratio`` high."""
    if size < 1 or aspect_ratio <= 0:
        raise InputError(f"size must be >= 1 and aspect_ratio > 0, got {size}, {aspect_ratio}",
                         field="size")
    return int(size), max(1, int(round(size / aspect_ratio)))


def _fit(lo: float, length: float, limit: float) -> tuple[float, float]:
    """Move the interval ``[lo, lo + length]`` into ``[0, limit]``; clip it only if longer."""
    if length >= limit:
        return 0.0, float(limit)
    start = min(max(lo, 0.0), limit - length)
    return start, start + length


def expand_box_to_aspect(box, width: int, height: int, aspect_ratio: float = 1.0,
                         scale: float = 1.2) -> np.ndarray:
    """The crop box of an area: scaled by ``scale`` about its centre, the short side expanded
    to ``aspect_ratio = W/H`` (if W/H > r: H = W / r, else W = H * r), then moved so it lies in
    the ``width x height`` image, clipped only along a side longer than the image."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = (x1 - x0) * scale, (y1 - y0) * scale
    if not (w > 0 and h > 0 and np.isfinite([w, h]).all()):
        raise InputError(f"cannot crop the degenerate box {tuple(box)}", field="box")
    if w / h > aspect_ratio:
        h = w / aspect_ratio
    else:
        w = h * aspect_ratio
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    ax0, ax1 = _fit(cx - w / 2.0, w, width)
    ay0, ay1 = _fit(cy - h / 2.0, h, height)
    return np.array([ax0, ay0, ax1, ay1])


def crop_window(expanded, width: int, height: int) -> tuple[int, int, int, int]:
    """Integer pixel window of a (float) expanded box: sides rounded, then kept in the image."""
    x0, y0, x1, y1 = (float(v) for v in expanded)
    out = []
    for lo, hi, limit in ((x0, x1, width), (y0, y1, height)):
        length = int(min(limit, max(1, round(hi - lo))))
        start = int(min(max(round(lo), 0), limit - length))
        out.append((start, start + length))
    (wx0, wx1), (wy0, wy1) = out
    return wx0, wy0, wx1, wy1


@dataclass(frozen=True)
class CropGeometry:
    """Where an area crop comes from and how large the point matcher's input is, before
    any pixel is resized: ``expanded`` and ``window`` as in :class:`Crop`; ``out``: the PM
    input ``(w, h)`` (after ``max_zoom``); ``resized``: ``(w, h)`` the window is resized
    to (``out`` with ``fit="stretch"``, the window's aspect inside it with ``"pad"``)."""

    box: tuple[float, float, float, float]
    expanded: tuple[float, float, float, float]
    window: tuple[int, int, int, int]
    out: tuple[int, int]
    resized: tuple[int, int]

    @property
    def pixels(self) -> int:
        """The point matcher's input pixels for this crop (``out``'s)."""
        return int(self.out[0] * self.out[1])

    @property
    def zoom(self) -> float:
        """How much the crop magnifies its window (the larger of the two axes' factors)."""
        wx0, wy0, wx1, wy1 = self.window
        return max(self.resized[0] / (wx1 - wx0), self.resized[1] / (wy1 - wy0))


def crop_geometry(shape, box, size: int = 480, aspect_ratio: float = 1.0, scale: float = 1.2,
                  fit: str = "stretch", max_zoom: float | None = None) -> CropGeometry:
    """The geometry :func:`crop_area` gives the area ``box`` of an image of ``shape``."""
    if fit not in ("stretch", "pad"):
        raise InputError(f"fit must be 'stretch' or 'pad', got {fit!r}", field="fit")
    height, width = shape[:2]
    out_w, out_h = pm_input_size(size, aspect_ratio)
    expanded = expand_box_to_aspect(box, width, height, aspect_ratio, scale)
    wx0, wy0, wx1, wy1 = crop_window(expanded, width, height)
    if max_zoom is not None:
        shrink = min(1.0, max_zoom * max((wx1 - wx0) / out_w, (wy1 - wy0) / out_h))
        out_w, out_h = max(32, int(round(out_w * shrink))), max(32, int(round(out_h * shrink)))
    ww, wh = wx1 - wx0, wy1 - wy0
    if fit == "stretch":
        rw, rh = out_w, out_h
    else:
        s = min(out_w / ww, out_h / wh)
        rw, rh = min(out_w, max(1, int(round(ww * s)))), min(out_h, max(1, int(round(wh * s))))
    return CropGeometry(box=tuple(float(v) for v in box),
                        expanded=tuple(float(v) for v in expanded),
                        window=(wx0, wy0, wx1, wy1), out=(out_w, out_h), resized=(rw, rh))


def crop_area(image: np.ndarray, box, size: int = 480, aspect_ratio: float = 1.0,
              scale: float = 1.2, fit: str = "stretch", max_zoom: float | None = None) -> Crop:
    """Crop the area ``box`` from the full-resolution ``image`` and resize it to the PM input.

    ``fit="stretch"`` resizes the window to exactly ``pm_input_size(size, aspect_ratio)``
    (per-axis scales differ only where the image border clipped the window);
    ``fit="pad"`` keeps the window's aspect and zero-pads bottom and right.
    ``max_zoom``: the PM input is made smaller (same aspect) where it would magnify the
    window more than this factor: a blurred 4x blow-up of a small area adds pixels, not
    detail (None: always the full PM size, SPEC 6 literally).
    """
    geo = crop_geometry(image.shape, box, size, aspect_ratio, scale, fit, max_zoom)
    wx0, wy0, wx1, wy1 = geo.window
    (out_w, out_h), (rw, rh) = geo.out, geo.resized
    patch = image[wy0:wy1, wx0:wx1]
    ww, wh = wx1 - wx0, wy1 - wy0
    interp = cv2.INTER_AREA if (rw < ww and rh < wh) else cv2.INTER_LINEAR
    resized = patch if (rw, rh) == (ww, wh) else cv2.resize(patch, (rw, rh), interpolation=interp)
    if (rw, rh) != (out_w, out_h):
        canvas = np.zeros((out_h, out_w) + image.shape[2:], dtype=image.dtype)
        canvas[:rh, :rw] = resized
        resized = canvas
    sx, sy = ww / rw, wh / rh
    return Crop(image=np.ascontiguousarray(resized), box=geo.box, expanded=geo.expanded,
                window=geo.window, scale=(sx, sy),
                offset=(0.5 * sx - 0.5 + wx0, 0.5 * sy - 0.5 + wy0), content=(rw, rh))
