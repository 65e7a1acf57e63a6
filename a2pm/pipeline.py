"""The A2PM pipeline: segment -> area graph -> area matching -> point matching -> fusion -> pose.

``Pipeline`` holds what is worth keeping across calls (the content-addressed
cache, the built point / area matchers); the networks themselves are loaded once
per process by their modules.  ``match(...)`` is the one-call form.

Every coordinate in the result is in pixels of the images as given (x right,
y down).  ``size`` is the point matcher's input size throughout: the longer side
of a whole image, the side of a square area crop.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import numpy as np

from . import allocator
from .area_graph import AreaGraph
from .area_matchers import available_area_matchers, get_area_matcher
from .auto_area import decide, evidence, make_auto_conf
from .cache import Cache, NullCache, content_key
from .config import merge_conf
from .device import resolve_device
from .errors import ConfigError
from .fusion import AreaFusion, FusionResult
from .fusion.matching import uses_shared_features
from .fusion.shared import ImageLevels
from .geometry import (Pose, check_estimator, check_intrinsics, estimate_fundamental,
                       pose_at_size)
from .image_io import check_image, resize_longer
from .parallel import both, can_run_both
from .point_matchers import Matches, available_matchers, get_matcher
from .segmentation import get_segmenter

__all__ = ["Pipeline", "MatchResult", "match"]

log = logging.getLogger(__name__)

#: bump when AreaGraph.build's output changes, so cached graphs of older code are not reused
GRAPH_VERSION = "1"


@dataclass(frozen=True)
class MatchResult:
    """What one image pair gives.

    ``matches``: the fused matches, pixels of the images as given.  ``areas``: one
    record per point-matched area pair (boxes, match count, kept, mean Sampson distance);
    empty for ``area="none"``.  ``area_pairs``: the pairs the area matcher proposed
    (``AreaMatch``, boxes and score) that the whole-image matches support (the fusion's
    ``min_support`` screen), of which the fusion point-matched ``areas``;
    ``screened_out``: the proposals the screen dropped; ``n_area_pairs``: all proposals.  ``pose``: R, t (X1 = R X0 + t, |t| = 1) and the inlier
    mask when K0 and K1 are given, else None; ``F``: the fundamental matrix when K
    is missing, ``F_inliers`` its MAGSAC++ inlier mask over ``matches``.  ``fallback_used``: no area pair was kept and the whole-image
    matches were returned.  ``timings``: seconds per stage; ``cache_hits``: per
    cached product.  ``area_used``: the area method that ran (``"none"``, ``"dmesa"``,
    ``"mesa"``; with ``area="auto"`` the rule's choice), ``auto_reason``: for ``"auto"``,
    the whole-image match's figures, the thresholds and which failed
    (:func:`a2pm.auto_area.decide`), else None.
    """

    matches: Matches
    areas: tuple = ()
    pose: Pose | None = None
    F: np.ndarray | None = None
    F_inliers: np.ndarray | None = None
    fallback_used: bool = False
    n_area_pairs: int = 0
    area_pairs: tuple = ()
    screened_out: tuple = ()
    timings: Mapping[str, float] = field(default_factory=dict)
    cache_hits: Mapping[str, bool] = field(default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    area_used: str = "none"
    auto_reason: Mapping[str, Any] | None = None


class _Timer:
    def __init__(self):
        self.timings: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t0


def area_choices() -> tuple[str, ...]:
    """What a match's ``area`` may be: every area matcher (``"none"`` among them) and
    ``"auto"`` (:mod:`a2pm.auto_area`)."""
    return (*available_area_matchers(), "auto")


def _check_area(area: str, allow_auto: bool = False) -> None:
    """A ``ConfigError`` unless ``area`` names an area matcher (``"none"`` among them), or
    with ``allow_auto`` is ``"auto"``."""
    allowed = area_choices() if allow_auto else available_area_matchers()
    if area not in allowed:
        raise ConfigError(f"unknown area method {area!r}; allowed: "
                          f"{', '.join(allowed)}", field="area")


@dataclass(frozen=True)
class _MatchOptions:
    """One match's choices, the pipeline's defaults filled in for those given as None."""

    area: str
    matcher: str
    size: int
    max_matches: int | None
    estimator: str
    estimator_threshold: float | None
    auto_conf: Mapping[str, Any] | None = None  # the rule's settings (merged), for "auto"

    def check(self) -> None:
        """Raise a ``ConfigError`` (or ``check_estimator``'s) for the first bad choice."""
        check_estimator(self.estimator, self.estimator_threshold)
        _check_area(self.area, allow_auto=True)
        if self.matcher not in available_matchers():
            raise ConfigError(f"unknown matcher {self.matcher!r}; allowed: "
                              f"{', '.join(available_matchers())}", field="matcher")
        size = self.size
        if not isinstance(size, int) or isinstance(size, bool) or not 32 <= size <= 4096:
            raise ConfigError(f"size must be a whole number of pixels in 32..4096, got {size!r}",
                              field="size")
        max_matches = self.max_matches
        if max_matches is not None and (not isinstance(max_matches, int) or max_matches < 1):
            raise ConfigError(f"max_matches must be a positive whole number, got {max_matches!r}",
                              field="max_matches")

    def settings(self, matcher_conf: Mapping[str, Any]) -> dict[str, Any]:
        """``MatchResult.settings``: these choices and the point matcher's conf."""
        out = {"area": self.area, "matcher": self.matcher, "size": self.size,
               "max_matches": self.max_matches, "matcher_conf": dict(matcher_conf),
               "estimator": self.estimator, "estimator_threshold": self.estimator_threshold}
        if self.area == "auto":
            out["auto_conf"] = dict(self.auto_conf)
        return out


def _checked_intrinsics(K0, K1) -> tuple:
    """Both intrinsics checked, or ``(None, None)``; a ``ConfigError`` when one is missing."""
    if (K0 is None) != (K1 is None):
        raise ConfigError("give both K0 and K1, or neither", field="K1" if K1 is None else "K0")
    if K0 is None:
        return None, None
    return check_intrinsics(K0, "K0"), check_intrinsics(K1, "K1")


@dataclass(frozen=True)
class _PairMatches:
    """The matching stages' output for one pair, before ``max_matches`` and the pose (the
    ``MatchResult`` fields of the same names)."""

    matches: Matches
    areas: tuple = ()
    fallback_used: bool = False
    n_area_pairs: int = 0
    area_pairs: tuple = ()
    screened_out: tuple = ()


def _split_screened(pairs: list, screened) -> tuple[list, list]:
    """``pairs`` parted, in order, into those the fusion's support screen passed (the
    indices ``screened``; None: all) and those it dropped."""
    passed = set(range(len(pairs)) if screened is None else screened)
    return ([p for i, p in enumerate(pairs) if i in passed],
            [p for i, p in enumerate(pairs) if i not in passed])


class Pipeline:
    """Area-to-point matching with models and caches reused across calls."""

    default_conf = {
        # choice (issue 28's rule: auto becomes the default where it beats none over the dev
        # pose sets): area="auto" (a2pm.auto_area: DMESA only where the whole-image match is
        # weak), AUC@10 mean over indoor / kitti00 / rgbd / strecha / temple at 640 82.3
        # against 82.1 for DMESA and 81.4 for none with ALIKED+LightGlue, 77.2 / 77.2 / 73.7
        # with XFeat+LighterGlue (README, "area=auto"); a pair it skips costs plain's time and
        # no segmentation, one it runs DMESA on 1.7-1.9x plain's.  The matcher (issue 11): the
        # best within 3 s a warm 640x480 pair on 2 CPU cores.  "none" / "dmesa" / "mesa" on
        # request.
        "area": "auto",
        "matcher": "aliked_lightglue",
        "segmenter": "mobilesam",  # SPEC 8: the only segmenter whose weights a package ships
        "size": 640,              # paper: 480 ("small") or 640 ("large"); choice: 640, the eval default
        "estimator": "opencv",    # SPEC 7: MAGSAC++; "poselib" (LO-RANSAC) on request
    }

    def __init__(self, conf: Mapping[str, Any] | None = None, device="auto",
                 cache: Cache | NullCache | None = None):
        self.conf = merge_conf(self.default_conf, conf, owner="pipeline")
        self.device = resolve_device(device)
        allocator.tune()  # large tensors without a page fault each (a2pm.allocator)
        self.cache = cache if cache is not None else Cache.disabled()
        self._built: dict[tuple, Any] = {}
        self._parts_lock = threading.RLock()

    # -- parts, built once per distinct configuration -------------------------------------
    def _part(self, kind: str, name: str, conf: Mapping[str, Any] | None):
        key = (kind, name, tuple(sorted((conf or {}).items())))
        with self._parts_lock:  # the two images of a pair may ask at once (a2pm.parallel)
            return self._build(key, kind, name, conf)

    def _build(self, key: tuple, kind: str, name: str, conf: Mapping[str, Any] | None):
        if key not in self._built:
            if kind == "matcher":
                self._built[key] = get_matcher(name, conf, device=self.device, cache=self.cache)
            elif kind == "area":
                self._built[key] = get_area_matcher(name, conf, device=self.device, cache=self.cache)
            elif kind == "segmenter":
                self._built[key] = get_segmenter(name, conf, device=self.device)
            else:
                self._built[key] = AreaFusion(conf)
        return self._built[key]

    def area_matcher(self, name: str, conf: Mapping[str, Any] | None = None):
        """The area matcher ``name`` with ``conf`` (built once, on this pipeline's cache)."""
        _check_area(name)
        return self._part("area", name, conf)

    def describe(self) -> list[dict]:
        """The parts built so far, in build order: ``kind`` (matcher, area, segmenter,
        fusion), ``name``, ``conf`` (the overrides they were built with) and ``version``
        where the part has one (the segmenter's weights)."""
        out = []
        for (kind, name, conf), part in self._built.items():
            entry = {"kind": kind, "name": name, "conf": dict(conf)}
            if getattr(part, "version", None) is not None:
                entry["version"] = part.version
            out.append(entry)
        return out

    def segment(self, image: np.ndarray, segmenter: str | None = None,
                conf: Mapping[str, Any] | None = None):
        """Boxes of one image, cached by content; returns (segmentation, cache hit)."""
        segmentation, hit, _ = self._segment(image, segmenter, conf)
        return segmentation, hit

    def _segment(self, image, segmenter, conf):
        seg = self._part("segmenter", segmenter or self.conf["segmenter"], conf)
        key = seg.cache_key(image)
        return (*self.cache.get_or_compute(key, lambda: seg.segment(image)), key)

    def prepare(self, image: np.ndarray, area: str | None = None,
                area_conf: Mapping[str, Any] | None = None, segmenter: str | None = None,
                segmenter_conf: Mapping[str, Any] | None = None, matcher: str | None = None,
                size: int | None = None, matcher_conf: Mapping[str, Any] | None = None,
                timings: dict | None = None,
                fusion_conf: Mapping[str, Any] | None = None) -> dict[str, bool]:
        """Compute (or find) everything a match with these settings caches per image: its
        segmentation and area graph, the area matcher's per-image products and, for a
        sparse matcher, its whole-image features at ``size`` (default: this pipeline's
        matcher and size) and, where the fusion's crops take shared features
        (``fusion_conf``'s ``crop_features``), the pyramid levels they take them from.
        Returns which were already cached; ``timings`` (a dict) gets the seconds per
        stage."""
        area = self.conf["area"] if area is None else area
        _check_area(area, allow_auto=True)
        area = "none" if area == "auto" else area  # "auto" segments a pair's images lazily
        image = check_image(image, "image")
        pm = self._part("matcher", matcher or self.conf["matcher"], matcher_conf)
        am = None if area == "none" else self._part("area", area, area_conf)
        size = size or self.conf["size"]
        segmenter_conf = self._segmenter_conf(pm, segmenter, segmenter_conf)
        graph, timer, hit = self._per_image(image, am, pm, size, segmenter, segmenter_conf,
                                            None if am is None else self._fusion(size, fusion_conf))
        if timings is not None:
            timings.update(timer.timings)
        hits = {}
        if hit is not None:  # as PointMatcher.prepare reports
            hits["features"] = hit
        if graph is not None:
            hits["segmentation"] = graph[1]
        return hits

    def graph(self, image: np.ndarray, segmenter=None, conf=None, timer: _Timer | None = None):
        """The area graph of one image and whether its segmentation was cached.  With a
        cache the graph is kept too, keyed by the segmentation's key (building it, k-means
        and all, took 10-20 ms an image)."""
        timer = timer or _Timer()
        with timer("segmentation"):
            segmentation, hit, seg_key = self._segment(image, segmenter, conf)
        with timer("area_graph"):
            size = (image.shape[1], image.shape[0])

            def build():
                return AreaGraph.build(segmentation.boxes, image_size=size)
            if not self.cache.enabled:
                return build(), hit
            key = content_key(seg_key.encode(), "area_graph",
                              {"conf": dict(AreaGraph.default_conf), "image_size": size},
                              GRAPH_VERSION)
            data, _ = self.cache.get_or_compute(key, lambda: build().to_dict())
            return AreaGraph.from_dict(data), hit

    def _segmenter_conf(self, pm, segmenter: str | None,
                        conf: Mapping[str, Any] | None) -> Mapping[str, Any] | None:
        """``conf`` with the point matcher's CPU preset (``cpu_segmenter_preset``) when the
        caller names no preset, the pipeline runs on the CPU (a GPU keeps the segmenter's
        own default, "quality") and the segmenter has that preset."""
        from .segmentation.registry import SEGMENTERS
        preset = pm.cpu_segmenter_preset
        cls = SEGMENTERS.get(segmenter or self.conf["segmenter"])
        if preset is None or self.device.type != "cpu" or cls is None or \
                preset not in cls.presets or (conf and conf.get("preset") is not None):
            return conf
        return {**(conf or {}), "preset": preset}

    def segmenter_conf_for(self, matcher: str, matcher_conf: Mapping[str, Any] | None = None,
                           segmenter_conf: Mapping[str, Any] | None = None,
                           segmenter: str | None = None) -> Mapping[str, Any] | None:
        """The segmenter settings a match with ``matcher`` segments with (its CPU preset
        when ``segmenter_conf`` names none): what a caller that records or pre-caches the
        segmentation must use."""
        return self._segmenter_conf(self._part("matcher", matcher, matcher_conf), segmenter,
                                    segmenter_conf)

    def _per_image(self, image: np.ndarray, am, pm, size: int, segmenter, segmenter_conf,
                   fusion: AreaFusion | None = None):
        """One image's cached products for a match (its graph, the area matcher's maps, the
        point matcher's whole-image features at ``size`` and, with ``fusion``'s shared crop
        features, its pyramid levels), their timings, and whether the whole-image features
        were cached already (None: the matcher keeps none); the match then finds them in
        the cache."""
        timer = _Timer()
        graph = None
        if am is not None:
            graph = self.graph(image, segmenter, segmenter_conf, timer)
            with timer("area_matching"):
                am.prepare(image)
        with timer("point_matching"):
            hit = pm.prepare(resize_longer(image, size)[0]).get("features")
            if fusion is not None and uses_shared_features(pm, fusion.conf):
                ImageLevels(pm, image, size, fusion.conf).prepare()  # the crops' features
        return graph, timer, hit

    # -- the whole pipeline ------------------------------------------------------------------
    def match(self, image0: np.ndarray, image1: np.ndarray, area: str | None = None,
              matcher: str | None = None, K0=None, K1=None, size: int | None = None,
              max_matches: int | None = None, matcher_conf: Mapping[str, Any] | None = None,
              area_conf: Mapping[str, Any] | None = None,
              fusion_conf: Mapping[str, Any] | None = None,
              segmenter: str | None = None, segmenter_conf: Mapping[str, Any] | None = None,
              estimator: str | None = None, estimator_threshold: float | None = None,
              auto_conf: Mapping[str, Any] | None = None) -> MatchResult:
        """Match one pair.  ``estimator``: ``"opencv"`` (MAGSAC++) or ``"poselib"``
        (LO-RANSAC) for the pose or F; ``estimator_threshold``: its inlier threshold in
        pixels at ``size`` for E, full-image pixels for F (None: the estimator's default,
        :data:`a2pm.geometry.DEFAULT_THRESHOLDS`).  ``area="auto"``: the whole images are
        matched first and the area stage runs only where that match is weak (the rule's
        settings: ``auto_conf``, over :data:`a2pm.auto_area.default_conf`)."""
        options = self._options(area, matcher, size, max_matches, estimator, estimator_threshold,
                                auto_conf)
        K0, K1 = _checked_intrinsics(K0, K1)
        image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
        pm = self._part("matcher", options.matcher, matcher_conf)
        am = None if options.area in ("none", "auto") else \
            self._part("area", options.area, area_conf)
        segmenter_conf = self._segmenter_conf(pm, segmenter, segmenter_conf)
        timer = _Timer()
        hits: dict[str, bool] = {}
        prepared = self._prepare_pair(image0, image1, am, pm, options.size,
                                      segmenter, segmenter_conf, timer, hits, fusion_conf)
        area_used, reason = options.area, None
        if options.area in ("none", "auto"):
            with timer("point_matching"):
                matches = match_whole(pm, image0, image1, options.size)
            matched = _PairMatches(matches)
        whole_pose = None  # auto with K: the whole-image match's pose, the answer's if no areas
        if options.area == "auto":
            if K0 is not None:
                with timer("pose"):
                    whole_pose = pose_at_size(matches.points0, matches.points1, image0.shape,
                                              image1.shape, K0, K1, options.size,
                                              options.estimator, options.estimator_threshold)
            with timer("auto"):
                area_used, reason = decide(evidence(matches, image0.shape, image1.shape,
                                                    options.size, options.auto_conf, K0, K1,
                                                    pose=whole_pose), options.auto_conf)
            if area_used != "none":  # the areas pay here: segment now, not before
                am = self._part("area", area_used, area_conf)
                later = _Timer()
                prepared = self._prepare_pair(image0, image1, am, pm, options.size,
                                              segmenter, segmenter_conf, later, hits,
                                              fusion_conf)
                for stage, seconds in later.timings.items():
                    timer.timings[stage] = timer.timings.get(stage, 0.0) + seconds
                graphs = self._pair_graphs(image0, image1, prepared, segmenter,
                                           segmenter_conf, timer, hits)
                matched = self._match_by_areas(pm, am, image0, image1, graphs, options.size,
                                               fusion_conf, timer,
                                               matches.inside(image0.shape, image1.shape))
        elif options.area != "none":
            graphs = self._pair_graphs(image0, image1, prepared, segmenter, segmenter_conf,
                                       timer, hits)
            matched = self._match_by_areas(pm, am, image0, image1, graphs, options.size,
                                           fusion_conf, timer)
        matches = matched.matches.top(options.max_matches)
        if whole_pose is not None and area_used == "none" and matches is matched.matches:
            pose, F, F_inliers = whole_pose, None, None  # the same matches: estimated above
        else:
            with timer("pose"):
                pose, F, F_inliers = _pose_or_fundamental(matches, image0.shape, image1.shape,
                                                          K0, K1, options)
        return MatchResult(matches=matches, areas=matched.areas, pose=pose, F=F,
                           F_inliers=None if F is None else np.asarray(F_inliers, dtype=bool),
                           fallback_used=matched.fallback_used,
                           n_area_pairs=matched.n_area_pairs, area_pairs=matched.area_pairs,
                           screened_out=matched.screened_out, timings=dict(timer.timings),
                           cache_hits=hits, settings=options.settings(pm.conf),
                           area_used=area_used, auto_reason=reason)

    def _options(self, area, matcher, size, max_matches, estimator,
                 estimator_threshold, auto_conf=None) -> _MatchOptions:
        """A match's choices, this pipeline's conf for those given as None, checked."""
        conf = self.conf
        options = _MatchOptions(area=conf["area"] if area is None else area,
                                matcher=conf["matcher"] if matcher is None else matcher,
                                size=conf["size"] if size is None else size,
                                max_matches=max_matches,
                                estimator=conf["estimator"] if estimator is None else estimator,
                                estimator_threshold=estimator_threshold)
        options.check()
        if auto_conf is not None and options.area != "auto":
            raise ConfigError("auto_conf is for area='auto'", field="auto_conf")
        if options.area == "auto":
            options = replace(options, auto_conf=make_auto_conf(auto_conf))
        return options

    def _prepare_pair(self, image0, image1, am, pm, size: int, segmenter, segmenter_conf,
                      timer: _Timer, hits: dict, fusion_conf=None):
        """With a cache, both images' own products computed (or found) at once
        (a2pm.parallel), their stages' wall times into ``timer``, and whether each image's
        whole-image features were cached already into ``hits`` (``features0`` /
        ``features1``, first call only); returns each image's ``(graph, segmentation
        hit)`` (None without ``am``).  Without a cache, None."""
        if not self.cache.enabled:
            return None
        fusion = None if am is None else self._fusion(size, fusion_conf)
        (g0, t0, f0), (g1, t1, f1) = both(
            lambda: self._per_image(image0, am, pm, size, segmenter, segmenter_conf, fusion),
            lambda: self._per_image(image1, am, pm, size, segmenter, segmenter_conf, fusion))
        for stage in set(t0.timings) | set(t1.timings):  # wall time: they overlapped
            timer.timings[stage] = max(t0.timings.get(stage, 0.0), t1.timings.get(stage, 0.0))
        for name, hit in (("features0", f0), ("features1", f1)):
            if hit is not None:
                hits.setdefault(name, hit)
        return g0, g1

    def _fusion(self, size: int, fusion_conf: Mapping[str, Any] | None) -> AreaFusion:
        """The fusion of a match at ``size`` with ``fusion_conf`` (built once)."""
        return self._part("fusion", "gam", {"size": size, "global_size": size,
                                            **(fusion_conf or {})})

    def _pair_graphs(self, image0, image1, prepared, segmenter, segmenter_conf, timer: _Timer,
                     hits: dict):
        """Both area graphs, from ``_prepare_pair`` or, without, built now one image after
        the other (timed in ``timer``); the cache hits of their segmentations into ``hits``."""
        if prepared is None:
            prepared = (self.graph(image0, segmenter, segmenter_conf, timer),
                        self.graph(image1, segmenter, segmenter_conf, timer))
        (graph0, hit0), (graph1, hit1) = prepared
        hits.update(segmentation0=hit0, segmentation1=hit1)
        return graph0, graph1

    def _match_by_areas(self, pm, am, image0, image1, graphs, size: int,
                        fusion_conf: Mapping[str, Any] | None, timer: _Timer,
                        global_matches: Matches | None = None) -> _PairMatches:
        """The area stage (``am``'s pairs of the two graphs) and the point / fusion stage
        (:class:`a2pm.fusion.AreaFusion` with ``pm``), the stages timed in ``timer``.
        ``global_matches``: the whole-image matches when already made (else the fusion
        makes them when it needs them)."""
        fusion = self._fusion(size, fusion_conf)
        if global_matches is None and fusion.screens() and can_run_both():
            # two jobs that need nothing of each other: the area pairs and the whole-image
            # matches that screen them, at once (one torch thread each on 2)
            def areas():
                with timer("area_matching"):
                    return am.match_areas(image0, image1, *graphs)

            def whole():
                with timer("global_matching"):
                    return fusion.match_whole(pm, image0, image1)
            pairs, global_matches = both(areas, whole)
        else:
            with timer("area_matching"):
                pairs = am.match_areas(image0, image1, *graphs)
        n_pairs = len(pairs)
        fused: FusionResult = fusion(pm, image0, image1, pairs, global_matches=global_matches,
                                     timings=timer.timings)
        passed, dropped = _split_screened(pairs, fused.screened)
        return _PairMatches(matches=fused.matches, areas=tuple(fused.areas),
                            fallback_used=fused.fallback_used, n_area_pairs=n_pairs,
                            area_pairs=tuple(passed), screened_out=tuple(dropped))


def match_whole(pm, image0: np.ndarray, image1: np.ndarray, size: int) -> Matches:
    """Plain matching: both images resized to longer side ``size``, matches in original pixels."""
    a, s0 = resize_longer(image0, size)
    b, s1 = resize_longer(image1, size)
    m = pm.match(a, b)
    return m.transformed(scale0=1 / s0, offset0=0.5 / s0 - 0.5, scale1=1 / s1, offset1=0.5 / s1 - 0.5)


def _pose_or_fundamental(matches: Matches, shape0, shape1, K0, K1, options: _MatchOptions):
    """``(pose, None, None)`` when K0 and K1 are given, else ``(None, F, F's inlier mask)``."""
    if K0 is not None:
        return pose_at_size(matches.points0, matches.points1, shape0, shape1, K0, K1,
                            options.size, options.estimator,
                            options.estimator_threshold), None, None
    F, F_inliers = estimate_fundamental(matches.points0, matches.points1,
                                        options.estimator_threshold, estimator=options.estimator)
    return None, F, F_inliers


def match(image0: np.ndarray, image1: np.ndarray, area: str = "dmesa", matcher: str = "xfeat_star",
          K0=None, K1=None, device="auto", cache: Cache | NullCache | None = None,
          **settings) -> MatchResult:
    """One-call form of :meth:`Pipeline.match` (models are still loaded once per process)."""
    return Pipeline(device=device, cache=cache).match(image0, image1, area=area, matcher=matcher,
                                                     K0=K0, K1=K1, **settings)
