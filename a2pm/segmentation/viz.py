"""A picture of an area graph over its image, for a person debugging.

The main panel shows every node's box over the (dimmed) image, coloured by
level, the largest first so small boxes stay on top; the line style says where
a node comes from (solid: a segment, dashed: fused by graph completion, dotted:
expanded), and each box carries its id and level.  A side panel is the legend
(level, size range, count) and the run's facts; a strip below repeats the image
once per level with only that level's boxes, which untangles the overlaps.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from ..image_io import to_rgb

__all__ = ["draw_areas", "LEVEL_COLOURS"]

# RGB, distinguishable and colour-blind friendly (Okabe-Ito), one per level.
LEVEL_COLOURS = ((0, 114, 178), (0, 158, 115), (230, 159, 0), (213, 94, 0), (204, 121, 167),
                 (86, 180, 233), (240, 228, 66))
_ROOT_COLOUR = (255, 255, 255)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _colour(level: int, n_levels: int) -> tuple[int, int, int]:
    if level >= n_levels:
        return _ROOT_COLOUR
    return LEVEL_COLOURS[level % len(LEVEL_COLOURS)]


def _dashed_rect(img: np.ndarray, p0, p1, colour, thickness: int, style: str) -> None:
    if style == "solid":
        cv2.rectangle(img, p0, p1, colour, thickness, cv2.LINE_AA)
        return
    dash, gap = (12, 7) if style == "dashed" else (2, 5)
    (x0, y0), (x1, y1) = p0, p1
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)),
                 ((x0, y1), (x0, y0))):
        length = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
        if length == 0:
            continue
        for s in range(0, length, dash + gap):
            e = min(s + dash, length)
            pa = (a[0] + (b[0] - a[0]) * s // length, a[1] + (b[1] - a[1]) * s // length)
            pb = (a[0] + (b[0] - a[0]) * e // length, a[1] + (b[1] - a[1]) * e // length)
            cv2.line(img, pa, pb, colour, thickness, cv2.LINE_AA)


def _label(img: np.ndarray, text: str, org: tuple[int, int], colour, scale: float,
           placed: list | None = None) -> None:
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    x = int(np.clip(org[0], 0, max(0, img.shape[1] - tw - 4)))
    y = int(np.clip(org[1], th + 4, img.shape[0] - 1))
    if placed is not None:  # move down past labels already drawn, so none hides another
        for _ in range(len(placed) + 1):
            hit = next((r for r in placed if x < r[2] and r[0] < x + tw + 4
                        and y - th - 4 < r[3] and r[1] < y + base), None)
            if hit is None:
                break
            y = hit[3] + th + 5
        y = int(min(y, img.shape[0] - 1))
        placed.append((x, y - th - 4, x + tw + 4, y + base))
    cv2.rectangle(img, (x, y - th - 4), (x + tw + 4, y + base - 2), colour, -1)
    luma = 0.299 * colour[0] + 0.587 * colour[1] + 0.114 * colour[2]
    cv2.putText(img, text, (x + 2, y - 2), _FONT, scale, (0, 0, 0) if luma > 140 else
                (255, 255, 255), 1, cv2.LINE_AA)


def _draw_nodes(canvas: np.ndarray, nodes: Sequence[Any], scale: float, n_levels: int,
                labels: bool, font: float) -> None:
    style = {"segment": "solid", "fused": "dashed", "expanded": "dotted"}
    order = sorted(nodes, key=lambda n: -(n.box[2] - n.box[0]) * (n.box[3] - n.box[1]))
    h, w = canvas.shape[:2]
    placed: list = []
    for n in order:
        if n.origin == "root":
            continue
        x0, y0, x1, y1 = (int(round(v * scale)) for v in n.box)
        x1, y1 = min(x1, w) - 1, min(y1, h) - 1
        colour = _colour(n.level, n_levels)
        thick = max(1, int(round(font * 2 * (1 + 0.5 * n.level))))
        _dashed_rect(canvas, (x0, y0), (x1, y1), colour, thick, style.get(n.origin, "solid"))
        if labels:
            _label(canvas, f"{n.id}:L{n.level}", (x0 + thick, y0 + thick + int(16 * font)),
                   colour, 0.4 * font, placed)


def _fit(image: np.ndarray, width: int) -> tuple[np.ndarray, float]:
    h, w = image.shape[:2]
    s = width / w
    out = cv2.resize(image, (width, max(1, int(round(h * s)))),
                     interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return out, s


def draw_areas(image: np.ndarray, graph: Any, title: str = "",
               facts: Iterable[str] = (), width: int = 1280) -> np.ndarray:
    """An RGB picture of ``graph`` (an :class:`~a2pm.area_graph.AreaGraph`) over ``image``."""
    rgb = to_rgb(np.ascontiguousarray(image))
    levels = tuple(graph.levels)
    n_levels = len(levels)
    base, s = _fit(rgb, width)
    dim = (base.astype(np.float32) * 0.6).astype(np.uint8)
    font = max(0.8, min(2.0, width / 900))
    main = dim.copy()
    _draw_nodes(main, graph.nodes, s, n_levels, True, font)

    # Legend / facts panel on the right.
    panel_w = int(340 * font)
    panel = np.full((max(main.shape[0], int(700 * font)), panel_w, 3), 24, np.uint8)
    y = int(28 * font)

    def line(text, colour=(230, 230, 230), bold=1):
        nonlocal y
        cv2.putText(panel, text, (10, y), _FONT, 0.5 * font, colour, bold, cv2.LINE_AA)
        y += int(22 * font)

    if title:
        line(title[:40], (255, 255, 255), 2)
    iw, ih = graph.image_size
    line(f"image {int(iw)}x{int(ih)}  nodes {len(graph) - 1} + root")
    line(f"inclusion {len(graph.inclusion)}  adjacency {len(graph.adjacency)}")
    for f in facts:
        line(str(f)[:48])
    y += int(8 * font)
    line("level  size (at 640x480)   count", (200, 200, 200))
    for lv in range(n_levels):
        lo = int(round(levels[lv] ** 0.5))
        hi = f"{int(round(levels[lv + 1] ** 0.5))}^2" if lv + 1 < n_levels else "..."
        count = len(graph.nodes_at_level(lv))
        c = _colour(lv, n_levels)
        cv2.rectangle(panel, (10, y - int(12 * font)), (10 + int(24 * font), y + 2), c, -1)
        cv2.putText(panel, f"L{lv}  {lo}^2 - {hi}", (int(42 * font), y), _FONT, 0.5 * font,
                    (230, 230, 230), 1, cv2.LINE_AA)
        cv2.putText(panel, str(count), (panel_w - int(50 * font), y), _FONT, 0.5 * font,
                    (230, 230, 230), 1, cv2.LINE_AA)
        y += int(24 * font)
    y += int(8 * font)
    for name, st in (("segment", "solid"), ("fused", "dashed"), ("expanded", "dotted")):
        count = sum(1 for n in graph.nodes if n.origin == name)
        _dashed_rect(panel, (10, y - int(12 * font)), (10 + int(24 * font), y + 2),
                     (230, 230, 230), max(1, int(font)), st)
        cv2.putText(panel, f"{name} ({st})  {count}", (int(42 * font), y), _FONT, 0.5 * font,
                    (230, 230, 230), 1, cv2.LINE_AA)
        y += int(24 * font)
    line("root = the whole image (not drawn)", (170, 170, 170))
    line("labels: node id : level", (170, 170, 170))
    used = min(panel.shape[0], y + int(4 * font))
    height = max(main.shape[0], used)
    panel = panel[:height]
    if main.shape[0] < height:
        main = np.concatenate([main, np.full((height - main.shape[0], main.shape[1], 3), 24,
                                             np.uint8)], axis=0)
    top = np.concatenate([main, panel], axis=1)

    # One small panel per level, only that level's boxes (two rows for wide images).
    aspect = rgb.shape[1] / max(1, rgb.shape[0])
    cols = max(1, n_levels if aspect <= 1.6 else -(-n_levels // 2))
    tile_w = top.shape[1] // cols
    tiles = []
    for lv in range(n_levels):
        t, ts = _fit(rgb, tile_w)
        t = (t.astype(np.float32) * 0.5).astype(np.uint8)
        nodes = graph.nodes_at_level(lv)
        _draw_nodes(t, nodes, ts, n_levels, False, max(0.6, font * tile_w / width))
        _label(t, f"L{lv}: {len(nodes)}", (4, int(20 * font)), _colour(lv, n_levels),
               0.45 * font)
        tiles.append(t)
    rows = []
    for r in range(0, len(tiles), cols):
        row = tiles[r:r + cols]
        row += [np.full_like(tiles[0], 24)] * (cols - len(row))
        rows.append(np.concatenate(row, axis=1))
    strip = np.concatenate(rows, axis=0) if rows else np.zeros((0, top.shape[1], 3), np.uint8)
    if strip.shape[1] < top.shape[1]:
        pad = np.full((strip.shape[0], top.shape[1] - strip.shape[1], 3), 24, np.uint8)
        strip = np.concatenate([strip, pad], axis=1)
    gap = np.full((int(6 * font), top.shape[1], 3), 24, np.uint8)
    return np.concatenate([top, gap, strip], axis=0)
