"""Area crops matched on their image's features, extracted once per image (issue 36).

Per-crop extraction (``crop_features="extract"``, SPEC 6 literally) makes every area crop
a new image for the point matcher: a pair that DMESA splits into two crops a side extracts
six times, and again for every pair the image is in.  With ``crop_features="shared"`` an
image is extracted once per matcher and pyramid level, cached by content like its
segmentation, and a crop takes the keypoints of the level nearest its own zoom that fall
inside its window (its budget, best scores first), moved into the window's frame; the
pair step (LightGlue, LighterGlue, mutual nearest neighbours) then runs on those subsets,
and each crop pair's matches are cached like a pair's.  ``crop_features="auto"`` (the
default) takes the matcher's own choice (``PointMatcher.crop_features``: shared for
ALIKED+LightGlue, per-crop extraction for the XFeat family; docs/performance.md).

The levels: the image at longer side ``size * 2**k`` for k = 0, 1, ... while that is at
most ``shared_max_scale`` (and ``max_zoom``) times its own longer side, upsampled levels
within :data:`MAX_UPSAMPLED_PIXELS` (k = 0 always: the whole-image match's input).  A level
holds as many keypoints as a full-size area crop would per pixel, times
:data:`LEVEL_DENSITY`, and never fewer than the matcher's own ``max_keypoints`` (so level
0 is plain matching's cached features whenever that is enough).  Levels are extracted
when a crop first needs them (``Pipeline.prepare`` asks for them ahead).
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from ..image_io import resize_longer
from ..parallel import both
from ..point_matchers.base import Matches
from .crop import Crop, CropGeometry, pm_input_size

__all__ = ["ImageLevels", "level_sides", "nearest_level", "crop_features", "match_shared",
           "LEVEL_DENSITY"]

#: choice (issue 36): a level's keypoints per pixel against a full-size crop's, so that a
#: crop's window holds its budget even where its keypoints are sparser than the level's
#: mean.  DMESA + ALIKED-LG on indoor (its 540 px images: level 0 only), AUC@10: 65.57 at
#: 1.5 (the level is plain's 2048 keypoints), 67.98 at 3 (3072), 66.44 extracting each crop
LEVEL_DENSITY = 3.0
#: choice: the most keypoints one level is extracted with (memory: 32k ALIKED keypoints
#: hold 16 MB of descriptors)
MAX_LEVEL_KEYPOINTS = 32768
#: choice (issue 36): the most pixels of a level above an image's own resolution.  A 640 x
#: 480 image's 2x level (1.23 Mpx) is made for its small areas, as per-crop extraction zooms
#: them up to ``max_zoom``; a 1296 x 968 photo's would be 5 Mpx (ALIKED: 4x its native
#: extraction) for areas whose native pixels are already as many as a crop's: its crops take
#: the native level
MAX_UPSAMPLED_PIXELS = 1.3e6
#: the keys a feature dict may rank its keypoints by, best first (ALIKED's, XFeat's)
_SCORE_KEYS = ("keypoint_scores", "scores")


def level_sides(shape, size: int, max_scale: float) -> list[int]:
    """The longer sides of an image's pyramid levels: ``size * 2**k`` while at most
    ``max_scale`` times the image's longer side, then that cap where it is over 1.25x the
    last; ``[size]`` at least.  Above the image's own resolution the cap is lowered so that
    a level holds at most :data:`MAX_UPSAMPLED_PIXELS` (never below the image's own)."""
    h, w = shape[:2]
    longer = max(h, w)
    cap = float(max_scale)
    if cap > 1.0:
        cap = max(1.0, min(cap, math.sqrt(MAX_UPSAMPLED_PIXELS / (h * w))))
    limit = int(round(longer * cap))
    sides = [int(size)]
    while sides[-1] * 2 <= limit:
        sides.append(sides[-1] * 2)
    if limit > sides[-1] * 1.25:  # the cap itself, where it is well above the last double
        sides.append(limit)
    return sides


def nearest_level(sides: Sequence[int], longer: int, zoom: float) -> int:
    """The level whose scale (side / ``longer``) is nearest ``zoom``, in ratio."""
    return int(np.argmin([abs(math.log(side / (longer * zoom))) for side in sides]))


def _level_budget(matcher, pixels: int, size: int, aspect_ratio: float,
                  crop_keypoints: int | None) -> int:
    """The ``max_keypoints`` of a level of ``pixels``: a full-size crop's keypoints per pixel
    times :data:`LEVEL_DENSITY`, rounded up to 1024 (few distinct budgets, few models),
    within the matcher's own ``max_keypoints`` and :data:`MAX_LEVEL_KEYPOINTS`."""
    own = int(matcher.conf["max_keypoints"])
    full = own
    if crop_keypoints is not None and getattr(matcher, "quadratic_in_keypoints", False):
        full = min(own, int(crop_keypoints))
    w, h = pm_input_size(size, aspect_ratio)
    want = LEVEL_DENSITY * full * pixels / (w * h)
    return int(min(MAX_LEVEL_KEYPOINTS, max(own, 1024 * math.ceil(want / 1024))))


class ImageLevels:
    """One image's pyramid for one matcher: each level's features extracted at most once
    (from the matcher's cache when it holds them), with the level's per-axis scale."""

    def __init__(self, matcher, image: np.ndarray, size: int, conf: Mapping):
        self.matcher, self.image, self.conf = matcher, image, conf
        max_scale = conf["shared_max_scale"]
        if conf["max_zoom"] is not None:
            max_scale = min(max_scale, conf["max_zoom"])
        self.sides = level_sides(image.shape, size, max_scale)
        self._levels: dict[int, tuple[dict, np.ndarray, str | None]] = {}

    def level_for(self, geometry: CropGeometry) -> int:
        return nearest_level(self.sides, max(self.image.shape[:2]), geometry.zoom)

    def features(self, k: int) -> tuple[dict, np.ndarray]:
        """Level ``k``'s features and its scale ``(sx, sy)`` (level pixels per image pixel)."""
        return self._level(k)[:2]

    def key(self, k: int) -> str | None:
        """The cache key of level ``k``'s features (None without a cache)."""
        return self._level(k)[2]

    def _level(self, k: int) -> tuple[dict, np.ndarray, str | None]:
        if k not in self._levels:
            level, scale = resize_longer(self.image, self.sides[k])
            budget = _level_budget(self.matcher, level.shape[0] * level.shape[1],
                                   self.sides[0], self.conf["aspect_ratio"],
                                   self.conf["crop_keypoints"])
            pm = self.matcher
            if budget != pm.conf["max_keypoints"]:
                pm = pm.variant(max_keypoints=budget)
            key = pm.feature_key(level) if pm.cache.enabled else None
            self._levels[k] = (pm.features(level, key), np.asarray(scale, dtype=np.float64), key)
        return self._levels[k]

    def prepare(self, levels: Sequence[int] | None = None) -> None:
        """Extract ``levels`` (default: all) now."""
        for k in range(len(self.sides)) if levels is None else levels:
            self.features(k)


def crop_features(feats: Mapping[str, np.ndarray], scale, window,
                  budget: int | None) -> dict:
    """The features of one level that fall in ``window`` (full-image pixels, exclusive),
    at most ``budget`` of them (best scores first; None: all), keypoints moved into the
    window's frame at the level's scale and ``image_size`` set to the window's size there."""
    kp = np.asarray(feats["keypoints"], dtype=np.float64)
    sx, sy = float(scale[0]), float(scale[1])
    x0, y0, x1, y1 = window
    # the window's pixel centres at the level, 0 .. side - 1 as in a crop of its own (the
    # learned matchers normalise keypoints by image_size and refuse any beyond it)
    q = kp - np.array([x0 * sx, y0 * sy])
    inside = ((q[:, 0] >= 0) & (q[:, 0] <= (x1 - x0) * sx - 1)
              & (q[:, 1] >= 0) & (q[:, 1] <= (y1 - y0) * sy - 1))
    idx = np.flatnonzero(inside)
    if budget is not None and len(idx) > budget:
        key = next((k for k in _SCORE_KEYS if k in feats), None)
        if key is None:
            idx = idx[:budget]
        else:
            order = np.argsort(-np.asarray(feats[key])[idx], kind="stable")[:budget]
            idx = np.sort(idx[order])
    n = len(kp)
    out = {key: np.asarray(value)[idx] for key, value in feats.items()
           if key != "image_size" and np.ndim(value) >= 1 and len(value) == n}
    out["keypoints"] = q[idx].astype(np.float32)
    if "image_size" in feats:
        out["image_size"] = np.array([(x1 - x0) * sx, (y1 - y0) * sy], dtype=np.float32)
    return out


def _shared_crop(geometry: CropGeometry, scale) -> Crop:
    """The :class:`Crop` of a window matched at a level of ``scale``: no pixels of its own,
    ``full = crop * (1 / s) + window origin + 0.5 / s - 0.5`` per axis."""
    sx, sy = float(scale[0]), float(scale[1])
    wx0, wy0, wx1, wy1 = geometry.window
    return Crop(image=None, box=geometry.box, expanded=geometry.expanded, window=geometry.window,
                scale=(1.0 / sx, 1.0 / sy),
                offset=(wx0 + 0.5 / sx - 0.5, wy0 + 0.5 / sy - 0.5),
                content=(int(round((wx1 - wx0) * sx)), int(round((wy1 - wy0) * sy))))


def match_shared(matcher, levels0: ImageLevels, levels1: ImageLevels,
                 geometries: Sequence[tuple[CropGeometry, CropGeometry]],
                 budgets: Sequence[int | None]) -> list[tuple[Crop, Crop, Matches]]:
    """Each crop pair matched on its windows' shared features: ``(crop0, crop1, matches)``
    with the matches in the crops' frames (``crop.to_full`` maps them back).  The levels
    the crops need are extracted first, the two images' at once."""
    picks = [(levels0.level_for(g0), levels1.level_for(g1)) for g0, g1 in geometries]
    both(lambda: levels0.prepare(sorted({k for k, _ in picks})),
         lambda: levels1.prepare(sorted({k for _, k in picks})))
    own = matcher.conf.get("max_keypoints")
    out = []
    for (g0, g1), (k0, k1), budget in zip(geometries, picks, budgets):
        budget = own if budget is None else budget
        (f0, s0), (f1, s1) = levels0.features(k0), levels1.features(k1)

        def compute():
            sub0 = crop_features(f0, s0, g0.window, budget)
            sub1 = crop_features(f1, s1, g1.window, budget)
            with torch.inference_mode():
                return matcher.match_features(sub0, sub1).as_dict()
        if matcher.cache.enabled:  # a crop pair matched before: its matches, from the cache
            key = matcher.pair_key(levels0.key(k0), levels1.key(k1),
                                   ("crops", list(g0.window), list(g1.window), budget))
            m, _ = matcher.cache.get_or_compute(key, compute)
        else:
            m = compute()
        out.append((_shared_crop(g0, s0), _shared_crop(g1, s1), Matches.from_dict(m)))
    return out
