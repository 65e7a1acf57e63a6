"""Point matching inside area pairs (batched) and on the whole images, in full-image pixels."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import InputError
from ..image_io import check_image, resize_longer
from ..point_matchers.base import Matches
from ._conf import make_conf
from .boxes import clip_box, parse_area_pairs, points_inside
from .crop import Crop, CropGeometry, crop_area, crop_geometry, pm_input_size
from .shared import ImageLevels, match_shared

log = logging.getLogger(__name__)

__all__ = ["AreaPairMatches", "crop_budget", "crop_features_of", "uses_shared_features",
           "match_area_pairs",
           "match_area_pairs_detailed", "match_global"]


@dataclass(frozen=True)
class AreaPairMatches:
    """What point matching gave for one area pair.

    ``box0``/``box1``: the area boxes clipped to the images, or the input boxes when
    they are degenerate (``valid`` False: not matched); ``crop0``/``crop1``: the crops
    (None when not valid); ``matches``: in full-image pixels, inside the boxes (or the
    crop windows, setting ``inside``); ``n_raw``: matches the PM returned for the crops.
    """

    box0: tuple[float, float, float, float]
    box1: tuple[float, float, float, float]
    valid: bool
    crop0: Crop | None
    crop1: Crop | None
    matches: Matches
    n_raw: int


def _run_matcher(matcher, pairs: list, batch_size: int) -> list[Matches]:
    out: list[Matches] = []
    for start in range(0, len(pairs), batch_size):
        chunk = pairs[start:start + batch_size]
        if hasattr(matcher, "match_batch"):
            got = list(matcher.match_batch(chunk))
        else:
            got = [matcher.match(a, b) for a, b in chunk]
        if len(got) != len(chunk):
            raise InputError(f"the point matcher returned {len(got)} results for {len(chunk)} pairs",
                             field="matcher")
        out.extend(got)
    return out


#: the fewest keypoints a crop's budget goes down to (choice: LightGlue needs a few hundred
#: candidates to find a pair's hundred-odd matches)
MIN_CROP_KEYPOINTS = 256


def crop_budget(matcher, a, b, size: int, aspect_ratio: float,
                keypoints: int | None) -> int | None:
    """The ``max_keypoints`` of a crop pair (None: the matcher's own); ``a``, ``b``: the
    crops (:class:`Crop` or :class:`CropGeometry`, anything with ``pixels``).

    Only for a matcher whose pair step is quadratic in keypoints: ``keypoints`` at the full
    PM input (``pm_input_size(size, aspect_ratio)`` pixels), in proportion to the larger
    crop's pixels below it, at least :data:`MIN_CROP_KEYPOINTS`, rounded to 64, and never
    more than the matcher's own ``max_keypoints``.
    """
    if keypoints is None or not getattr(matcher, "quadratic_in_keypoints", False) \
            or "max_keypoints" not in matcher.conf:
        return None
    full_w, full_h = pm_input_size(size, aspect_ratio)
    pixels = max(a.pixels, b.pixels)
    budget = keypoints * min(1.0, pixels / (full_w * full_h))
    budget = max(MIN_CROP_KEYPOINTS, 64 * int(round(budget / 64)))
    return None if budget >= matcher.conf["max_keypoints"] else budget


def _run_budgeted(matcher, pairs: list, budgets: list, batch_size: int) -> list[Matches]:
    """:func:`_run_matcher` per keypoint budget (pairs of one budget still batched), in order."""
    out: list[Matches | None] = [None] * len(pairs)
    for budget in dict.fromkeys(budgets):
        idx = [i for i, b in enumerate(budgets) if b == budget]
        pm = matcher if budget is None else matcher.variant(max_keypoints=budget)
        for i, m in zip(idx, _run_matcher(pm, [pairs[i] for i in idx], batch_size)):
            out[i] = m
    return out


def crop_features_of(matcher, mode: str) -> str:
    """The crop route a ``crop_features`` setting means for ``matcher``: ``"auto"`` is the
    matcher's own (``PointMatcher.crop_features``), the others themselves."""
    return getattr(matcher, "crop_features", "extract") if mode == "auto" else mode


def uses_shared_features(matcher, conf: Mapping[str, Any]) -> bool:
    """Whether the crops of ``matcher`` take their image's shared features (setting
    ``crop_features``, :func:`crop_features_of`; a matcher without per-image features always
    extracts per crop)."""
    return crop_features_of(matcher, conf["crop_features"]) == "shared" \
        and getattr(matcher, "per_image_features", False) and "max_keypoints" in matcher.conf


def match_area_pairs_detailed(matcher, image0: np.ndarray, image1: np.ndarray, area_pairs: Any,
                              size: int | None = None,
                              conf: Mapping[str, Any] | None = None) -> list[AreaPairMatches]:
    """Crop every area pair (E -> C), match the crops in batches, map back, keep inside matches.

    ``area_pairs``: anything :func:`~a2pm.fusion.boxes.parse_area_pairs` accepts, boxes in
    pixels of ``image0``/``image1``.  ``size`` overrides ``conf["size"]``.  A degenerate
    pair (a box under one pixel after clipping to its image) is not matched and gets
    empty matches; the result has one entry per input pair, in order.
    """
    conf = make_conf({**dict(conf or {}), **({} if size is None else {"size": size})})
    image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
    (h0, w0), (h1, w1) = image0.shape[:2], image1.shape[:2]
    parsed = parse_area_pairs(area_pairs)
    kw = dict(size=conf["size"], aspect_ratio=conf["aspect_ratio"], scale=conf["crop_scale"],
              fit=conf["fit"], max_zoom=conf["max_zoom"])
    geometries: list[tuple[CropGeometry, CropGeometry] | None] = []
    for i, (b0, b1) in enumerate(parsed):
        c0, c1 = clip_box(b0, w0, h0), clip_box(b1, w1, h1)
        if c0 is None or c1 is None:
            log.warning("area pair %d skipped: degenerate box %s / %s", i, b0.tolist(), b1.tolist())
            geometries.append(None)
            continue
        geometries.append((crop_geometry(image0.shape, c0, **kw),
                           crop_geometry(image1.shape, c1, **kw)))
    todo = [g for g in geometries if g is not None]
    budgets = [crop_budget(matcher, a, b, conf["size"], conf["aspect_ratio"], conf["crop_keypoints"])
               for a, b in todo]
    if uses_shared_features(matcher, conf):
        raw = iter(match_shared(matcher, ImageLevels(matcher, image0, conf["size"], conf),
                                ImageLevels(matcher, image1, conf["size"], conf), todo, budgets))
    else:
        crops = [(crop_area(image0, a.box, **kw), crop_area(image1, b.box, **kw)) for a, b in todo]
        got = _run_budgeted(matcher, [(a.image, b.image) for a, b in crops], budgets,
                            conf["batch_size"])
        raw = iter([(a, b, m) for (a, b), m in zip(crops, got)])
    out = []
    for (b0, b1), pair in zip(parsed, geometries):
        if pair is None:
            out.append(AreaPairMatches(tuple(b0.tolist()), tuple(b1.tolist()), False, None, None,
                                       Matches.empty(), 0))
            continue
        a, b, m = next(raw)
        full = m.transformed(a.scale, a.offset, b.scale, b.offset)
        lim0, lim1 = (a.box, b.box) if conf["inside"] == "area" else (a.window, b.window)
        keep = points_inside(full.points0, lim0) & points_inside(full.points1, lim1)
        out.append(AreaPairMatches(a.box, b.box, True, a, b, full.select(keep), len(m)))
    return out


def match_area_pairs(matcher, image0: np.ndarray, image1: np.ndarray, area_pairs: Any,
                     size: int | None = None,
                     conf: Mapping[str, Any] | None = None) -> list[Matches]:
    """The matches of every area pair in full-image pixels (see :func:`match_area_pairs_detailed`)."""
    return [r.matches for r in match_area_pairs_detailed(matcher, image0, image1, area_pairs,
                                                         size, conf)]


def match_global(matcher, image0: np.ndarray, image1: np.ndarray,
                 size: int | None = 640) -> Matches:
    """Whole-image point matches: both images resized to the longer side ``size`` (None: as
    they are), matched, and mapped back to full-image pixels."""
    image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
    a, s0 = resize_longer(image0, size)
    b, s1 = resize_longer(image1, size)
    m = matcher.match(a, b)
    return m.transformed(1.0 / s0, 0.5 / s0 - 0.5, 1.0 / s1, 0.5 / s1 - 0.5).inside(
        image0.shape, image1.shape)
