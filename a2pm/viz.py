"""A picture of one match, for a person debugging: the two images side by side.

Both images are shown gray and dimmed, so everything in colour is drawn: the point
matches as lines (green: inliers of the pose or F, red: outliers, yellow: no inlier mask),
each point-matched area pair as one box in each image in the same colour (solid: kept by the
fusion, dotted: matched but not kept), the proposals the support screen dropped as dashed gray
boxes, and a text strip below with the run's facts (matcher, area method, matches, inliers,
pose kind, seconds per stage).

``draw_match`` takes a :class:`~a2pm.pipeline.MatchResult` or the JSON document of
``POST /v1/match`` (or ``a2pm match --json``): :func:`match_view` brings both to one shape.
"""

from __future__ import annotations

from typing import Any, Mapping

import cv2
import numpy as np

from .geometry import scale_points
from .image_io import to_gray
from .segmentation.viz import LEVEL_COLOURS, _dashed_rect

__all__ = ["draw_match", "match_view", "display_scale", "AREA_COLOURS", "INLIER_COLOUR",
           "OUTLIER_COLOUR", "UNKNOWN_COLOUR"]

#: RGB, one per area pair in order (cycled): the Okabe-Ito palette of the area-graph picture
AREA_COLOURS = LEVEL_COLOURS
INLIER_COLOUR = (40, 220, 40)
OUTLIER_COLOUR = (230, 30, 30)
UNKNOWN_COLOUR = (240, 228, 66)  # no inlier mask (e.g. a pose that failed)
_SCREENED_COLOUR = (190, 190, 190)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BG = 24


def _get(obj, key, default=None):
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _boxes(records) -> list[dict]:
    out = []
    for r in records or ():
        out.append({"box0": [float(v) for v in _get(r, "box0")],
                    "box1": [float(v) for v in _get(r, "box1")],
                    "kept": bool(_get(r, "kept", True))})
    return out


def match_view(result: Any) -> dict:
    """What the picture needs, from a ``MatchResult`` or the service's JSON dict.

    Keys: ``points0`` / ``points1`` (N x 2 float, original pixels), ``inliers`` (N bools or
    None), ``areas`` (``box0``, ``box1``, ``kept``), ``screened_out`` (``box0``, ``box1``),
    ``matcher``, ``area``, ``area_used`` (None when the result does not say), ``pose_kind``
    (``"essential"``, ``"fundamental"`` or ``"none"``), ``n_inliers``, ``timings``."""
    settings = dict(_get(result, "settings") or {})
    if isinstance(result, Mapping):
        m = result.get("matches") or {}
        p0 = np.asarray(m.get("points0") or [], dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(m.get("points1") or [], dtype=np.float64).reshape(-1, 2)
        pose = result.get("pose") or {}
        mask = pose.get("inlier_mask", pose.get("inliers"))
        inliers = None if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        kind = ("essential" if pose.get("R") is not None
                else "fundamental" if pose.get("F") is not None else "none")
    else:
        p0, p1 = result.matches.points0, result.matches.points1
        if result.pose is not None:
            inliers, kind = np.asarray(result.pose.inliers, dtype=bool).reshape(-1), "essential"
        elif result.F is not None:
            inliers, kind = result.F_inliers, "fundamental"
        else:
            inliers, kind = None, "none"
    if inliers is not None and len(inliers) != len(p0):
        inliers = None
    return {"points0": p0, "points1": p1, "inliers": inliers,
            "areas": _boxes(_get(result, "areas")),
            "screened_out": _boxes(_get(result, "screened_out")),
            "matcher": settings.get("matcher", "?"), "area": settings.get("area", "?"),
            "area_used": _get(result, "area_used", settings.get("area_used")),
            "pose_kind": kind, "n_inliers": None if inliers is None else int(np.sum(inliers)),
            "timings": {k: float(v) for k, v in (_get(result, "timings") or {}).items()}}


def display_scale(shape0, shape1, max_width: int = 1600) -> float:
    """The one scale both images are drawn at: the side-by-side width capped at
    ``max_width`` (never enlarged)."""
    return min(1.0, max_width / float(shape0[1] + shape1[1]))


def _panel(image: np.ndarray, s: float) -> np.ndarray:
    gray = to_gray(np.ascontiguousarray(image))
    if s != 1.0:
        w, h = max(1, int(round(gray.shape[1] * s))), max(1, int(round(gray.shape[0] * s)))
        gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    return (gray.astype(np.float32) * 0.6).astype(np.uint8)


def _thin(n: int, max_lines: int | None) -> np.ndarray:
    if max_lines is None or n <= max_lines:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(0, max_lines)).round().astype(int))


def _box_pts(box, s: float, dx: int, w: int, h: int):
    x0, y0, x1, y1 = (int(round(v * s)) for v in box)
    return ((int(np.clip(x0, 0, w - 1)) + dx, int(np.clip(y0, 0, h - 1))),
            (int(np.clip(x1 - 1, 0, w - 1)) + dx, int(np.clip(y1 - 1, 0, h - 1))))


def _facts(view: dict, n: int, drawn: int) -> list[str]:
    area = view["area"] + (f" (used: {view['area_used']})" if view["area_used"] else "")
    kept = sum(a["kept"] for a in view["areas"])
    inl = "-" if view["n_inliers"] is None else str(view["n_inliers"])
    lines = [f"matcher {view['matcher']}   area {area}   area pairs {kept} kept / "
             f"{len(view['areas'])} matched / {len(view['screened_out'])} screened out",
             f"matches {n} (drawn {drawn})   inliers {inl}   pose {view['pose_kind']}"]
    stages = [f"{k} {v:.2f}s" for k, v in view["timings"].items()]
    for i in range(0, len(stages), 5):
        lines.append(("seconds: " if i == 0 else "         ") + "   ".join(stages[i:i + 5]))
    return lines


def draw_match(image0: np.ndarray, image1: np.ndarray, result: Any,
               max_lines: int | None = 500, inliers_only: bool = False,
               max_width: int = 1600, notes: list[str] | None = None) -> np.ndarray:
    """An RGB uint8 picture of ``result`` (a ``MatchResult`` or the ``/v1/match`` JSON)
    over ``image0`` | ``image1`` (gray or colour).  Both images are drawn at
    :func:`display_scale` (the canvas at most ``max_width`` wide), image 1 right of image 0,
    the shorter one padded below.  ``max_lines``: at most this many match lines, thinned
    evenly over the matches (None: all); ``inliers_only``: only the inliers' lines (when
    there is an inlier mask); ``notes``: lines of text put first in the strip below."""
    view = match_view(result)
    s = display_scale(image0.shape, image1.shape, max_width)
    a, b = _panel(image0, s), _panel(image1, s)
    h = max(a.shape[0], b.shape[0])
    canvas = np.full((h, a.shape[1] + b.shape[1]), _BG, np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a
    canvas[:b.shape[0], a.shape[1]:] = b
    canvas = cv2.cvtColor(canvas, cv2.COLOR_GRAY2RGB)
    dx = a.shape[1]
    font = max(0.5, min(1.5, canvas.shape[1] / 1280))
    thick = max(1, int(round(2 * font)))

    for r in view["screened_out"]:  # under the matched pairs
        for box, off, img in ((r["box0"], 0, a), (r["box1"], dx, b)):
            _dashed_rect(canvas, *_box_pts(box, s, off, img.shape[1], img.shape[0]),
                         _SCREENED_COLOUR, max(1, thick - 1), "dashed")

    p0, p1, inliers = view["points0"], view["points1"], view["inliers"]
    idx = np.arange(len(p0))
    if inliers_only and inliers is not None:
        idx = idx[inliers]
    idx = idx[_thin(len(idx), max_lines)]
    q0, q1 = scale_points(p0[idx], s), scale_points(p1[idx], s)
    q1[:, 0] += dx
    radius = max(1, thick)
    for j, i in enumerate(idx):
        colour = UNKNOWN_COLOUR if inliers is None else (
            INLIER_COLOUR if inliers[i] else OUTLIER_COLOUR)
        u = (int(round(q0[j, 0])), int(round(q0[j, 1])))
        v = (int(round(q1[j, 0])), int(round(q1[j, 1])))
        cv2.line(canvas, u, v, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, u, radius, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, v, radius, colour, -1, cv2.LINE_AA)

    for k, r in enumerate(view["areas"]):  # on top, so the lines do not hide them
        colour = AREA_COLOURS[k % len(AREA_COLOURS)]
        style = "solid" if r["kept"] else "dotted"
        for box, off, img in ((r["box0"], 0, a), (r["box1"], dx, b)):
            _dashed_rect(canvas, *_box_pts(box, s, off, img.shape[1], img.shape[0]),
                         colour, thick + (1 if r["kept"] else 0), style)

    lines = list(notes or ()) + _facts(view, len(p0), len(idx))
    step = int(24 * font)
    strip = np.full((step * len(lines) + int(12 * font), canvas.shape[1], 3), _BG, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(strip, text, (10, int(8 * font) + step * (i + 1) - int(6 * font)), _FONT,
                    0.5 * font, (230, 230, 230), 1, cv2.LINE_AA)
    return np.concatenate([canvas, strip], axis=0)
