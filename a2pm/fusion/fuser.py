"""The A2PM fusion stage: crop E -> C, point matching inside areas, GAM, global collection."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any, ClassVar, Mapping

import numpy as np

from ..image_io import check_image
from ._conf import default_conf, make_conf
from .gam import FusionResult, GlobalMatches, call_once, resolve_global, geometric_area_matching
from .matching import match_area_pairs_detailed, match_global
from .select import select_area_pairs, support_counts, support_from_counts, support_screen

log = logging.getLogger(__name__)

__all__ = ["AreaFusion"]


class AreaFusion:
    """Fuse the point matches of area pairs into one set of full-image matches (SPEC 6).

    ``conf`` overrides :data:`a2pm.fusion.default_conf` (merged once, never mutated)::

        fusion = AreaFusion({"size": 640})
        result = fusion(matcher, image0, image1, area_matches)   # FusionResult
    """

    default_conf: ClassVar[Mapping[str, Any]] = default_conf

    def __init__(self, conf: Mapping[str, Any] | None = None):
        self.conf = make_conf(conf)

    def screens(self) -> bool:
        """Whether the proposals are screened by the whole-image matches (so those are needed
        before any area crop is matched, whatever the pairs)."""
        return self.conf["select_by"] == "support" or self.conf["min_support"] is not None

    def match_whole(self, matcher, image0: np.ndarray, image1: np.ndarray):
        """The whole-image matches GAM and the support screen use: both images at
        ``conf["global_size"]``, in full-image pixels."""
        return match_global(matcher, image0, image1, self.conf["global_size"])

    def __call__(self, matcher, image0: np.ndarray, image1: np.ndarray, area_pairs: Any,
                 global_matches: GlobalMatches = None,
                 timings: dict[str, float] | None = None) -> FusionResult:
        """Match inside every area pair and fuse with GAM.

        ``area_pairs``: ``AreaMatch`` objects (anything with ``.box0``/``.box1``),
        ``(box0, box1)`` pairs or an ``N x 2 x 4`` array, in pixels of the given images.
        ``global_matches``: whole-image matches in full-image pixels, or a callable, or
        None to let ``matcher`` compute them at ``conf["global_size"]`` only when GAM needs
        them (collection or fallback).
        Proposals the whole-image matches speak against are dropped first
        (:func:`~a2pm.fusion.select.support_screen`, ``min_support``, ``min_joining``;
        ``FusionResult.screened`` lists the indices that passed); of the rest only the pairs
        :func:`~a2pm.fusion.select.select_area_pairs` picks are matched (``max_areas``,
        ``select_overlap``); ``FusionResult.areas`` lists those.
        ``timings``: when given, seconds are added under ``point_matching`` (the area
        crops), ``global_matching`` (whole images, only if needed) and ``fusion`` (GAM).
        """
        timings = {} if timings is None else timings

        def timed(stage, fn, *args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0

        image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
        area_pairs = [] if area_pairs is None else list(area_pairs)
        if global_matches is None:
            def global_matches():
                return timed("global_matching", self.match_whole, matcher, image0, image1)
        global_matches = call_once(global_matches)
        support, passed = None, list(range(len(area_pairs)))
        if area_pairs and self.screens():
            counts = support_counts(area_pairs, resolve_global(global_matches))
            passed = [int(i) for i in np.flatnonzero(support_screen(
                counts, self.conf["min_support"], self.conf["min_joining"]))]
            if self.conf["select_by"] == "support":
                support = support_from_counts(counts)[passed]
        proposals = area_pairs
        area_pairs = [proposals[i] for i in passed]
        chosen = select_area_pairs(area_pairs, self.conf["max_areas"], self.conf["select_overlap"],
                                   support)
        area_pairs = [area_pairs[i] for i in chosen]
        per_area = timed("point_matching", match_area_pairs_detailed, matcher, image0, image1,
                         area_pairs, conf=self.conf)
        t_fusion, g_before = time.perf_counter(), timings.get("global_matching", 0.0)
        result = geometric_area_matching(
            [r.matches if r.valid else None for r in per_area],
            [(r.box0, r.box1) for r in per_area], image0.shape, image1.shape,
            global_matches=global_matches, conf=self.conf,
            windows=[(r.crop0.window, r.crop1.window) if r.valid else None for r in per_area])
        result = replace(result, screened=tuple(passed), areas=tuple(
            replace(rec, score=None if getattr(pair, "score", None) is None else float(pair.score))
            for rec, pair in zip(result.areas, area_pairs)))
        # GAM's own time, without the global matching it may have triggered
        timings["fusion"] = (timings.get("fusion", 0.0) + time.perf_counter() - t_fusion
                             - (timings.get("global_matching", 0.0) - g_before))
        return result

    def describe(self) -> dict:
        return {"conf": dict(self.conf)}

    def __repr__(self) -> str:
        return f"AreaFusion({dict(self.conf)})"
