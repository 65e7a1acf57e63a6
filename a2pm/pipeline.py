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
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from . import allocator
from .area_graph import AreaGraph
from .area_matchers import available_area_matchers, get_area_matcher
from .cache import Cache, NullCache, content_key
from .config import merge_conf
from .device import resolve_device
from .errors import ConfigError
from .fusion import AreaFusion, FusionResult
from .geometry import (Pose, check_estimator, check_intrinsics, estimate_fundamental,
                       estimate_pose, scale_intrinsics)
from .image_io import check_image, longer_side_scale, resize_longer
from .parallel import both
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
    cached product.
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


class Pipeline:
    """Area-to-point matching with models and caches reused across calls."""

    default_conf = {
        # choice (issue 11): the best measured combination over the dev pose sets at <= 3 s a
        # warm 640x480 pair on 2 CPU cores (docs/results.md, "Which combination is best"):
        # ALIKED+LightGlue alone, AUC@10 mean 76.9 over indoor / kitti00 / rgbd against 76.2
        # for DMESA + ALIKED+LightGlue (1.8-2.2 s, 1.7-1.9x plain's 0.9-1.2 s since issue 13's
        # speed-ups; +7.5 on temple, -1.2 on kitti00) and 73.4 for DMESA + XFeat+LighterGlue.
        # area="dmesa" / "mesa" on request.
        "area": "none",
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
        if name not in available_area_matchers():
            raise ConfigError(f"unknown area method {name!r}; allowed: "
                              f"{', '.join(available_area_matchers())}", field="area")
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
                segmenter_conf: Mapping[str, Any] | None = None) -> dict[str, bool]:
        """Compute (or find) everything cached per image for ``area``: its segmentation, the
        area matcher's per-image products and, for a sparse default matcher, its features at
        the default size.  Returns which were already cached."""
        area = self.conf["area"] if area is None else area
        if area not in available_area_matchers():
            raise ConfigError(f"unknown area method {area!r}; allowed: "
                              f"{', '.join(available_area_matchers())}", field="area")
        image = check_image(image, "image")
        # the point matcher's per-image features (sparse matchers), at the default size
        hits = self._part("matcher", self.conf["matcher"], None).prepare(
            resize_longer(image, self.conf["size"])[0])
        if area == "none":
            return hits
        _, hit = self.segment(image, segmenter, segmenter_conf)
        self._part("area", area, area_conf).prepare(image)
        return {**hits, "segmentation": hit}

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

    def _per_image(self, image: np.ndarray, am, pm, size: int, segmenter, segmenter_conf):
        """One image's cached products for a match (its graph, the area matcher's maps, the
        point matcher's whole-image features at ``size``) and their timings; the match then
        finds them in the cache."""
        timer = _Timer()
        graph = None
        if am is not None:
            graph = self.graph(image, segmenter, segmenter_conf, timer)
            with timer("area_matching"):
                am.prepare(image)
        with timer("point_matching"):
            pm.prepare(resize_longer(image, size)[0])
        return graph, timer

    # -- the whole pipeline ------------------------------------------------------------------
    def match(self, image0: np.ndarray, image1: np.ndarray, area: str | None = None,
              matcher: str | None = None, K0=None, K1=None, size: int | None = None,
              max_matches: int | None = None, matcher_conf: Mapping[str, Any] | None = None,
              area_conf: Mapping[str, Any] | None = None,
              fusion_conf: Mapping[str, Any] | None = None,
              segmenter: str | None = None, segmenter_conf: Mapping[str, Any] | None = None,
              estimator: str | None = None, estimator_threshold: float | None = None
              ) -> MatchResult:
        """Match one pair.  ``estimator``: ``"opencv"`` (MAGSAC++) or ``"poselib"``
        (LO-RANSAC) for the pose or F; ``estimator_threshold``: its inlier threshold in
        pixels at ``size`` for E, full-image pixels for F (None: the estimator's default,
        :data:`a2pm.geometry.DEFAULT_THRESHOLDS`)."""
        area = self.conf["area"] if area is None else area
        estimator = self.conf["estimator"] if estimator is None else estimator
        check_estimator(estimator, estimator_threshold)
        matcher_name = self.conf["matcher"] if matcher is None else matcher
        size = self.conf["size"] if size is None else size
        if area not in available_area_matchers():
            raise ConfigError(f"unknown area method {area!r}; allowed: "
                              f"{', '.join(available_area_matchers())}", field="area")
        if matcher_name not in available_matchers():
            raise ConfigError(f"unknown matcher {matcher_name!r}; allowed: "
                              f"{', '.join(available_matchers())}", field="matcher")
        if not isinstance(size, int) or isinstance(size, bool) or not 32 <= size <= 4096:
            raise ConfigError(f"size must be a whole number of pixels in 32..4096, got {size!r}",
                              field="size")
        if max_matches is not None and (not isinstance(max_matches, int) or max_matches < 1):
            raise ConfigError(f"max_matches must be a positive whole number, got {max_matches!r}",
                              field="max_matches")
        if (K0 is None) != (K1 is None):
            raise ConfigError("give both K0 and K1, or neither", field="K1" if K1 is None else "K0")
        if K0 is not None:
            K0, K1 = check_intrinsics(K0, "K0"), check_intrinsics(K1, "K1")
        image0, image1 = check_image(image0, "image0"), check_image(image1, "image1")
        pm = self._part("matcher", matcher_name, matcher_conf)
        timer = _Timer()
        hits: dict[str, bool] = {}
        records: tuple = ()
        pairs, dropped = [], []
        fallback = False
        n_pairs = 0
        am = None if area == "none" else self._part("area", area, area_conf)
        if self.cache.enabled:  # the two images' own products at once (a2pm.parallel)
            (g0, t0), (g1, t1) = both(
                lambda: self._per_image(image0, am, pm, size, segmenter, segmenter_conf),
                lambda: self._per_image(image1, am, pm, size, segmenter, segmenter_conf))
            for stage in set(t0.timings) | set(t1.timings):  # wall time: they overlapped
                timer.timings[stage] = max(t0.timings.get(stage, 0.0), t1.timings.get(stage, 0.0))
        if area == "none":
            with timer("point_matching"):
                matches = match_whole(pm, image0, image1, size)
        else:
            if self.cache.enabled:
                (graph0, hits["segmentation0"]), (graph1, hits["segmentation1"]) = g0, g1
            else:
                graph0, hits["segmentation0"] = self.graph(image0, segmenter, segmenter_conf, timer)
                graph1, hits["segmentation1"] = self.graph(image1, segmenter, segmenter_conf, timer)
            with timer("area_matching"):
                pairs = am.match_areas(image0, image1, graph0, graph1)
            n_pairs = len(pairs)
            fusion = self._part("fusion", "gam", {"size": size, "global_size": size,
                                                  **(fusion_conf or {})})
            fused: FusionResult = fusion(pm, image0, image1, pairs, timings=timer.timings)
            matches, records, fallback = fused.matches, fused.areas, fused.fallback_used
            screened = set(range(len(pairs)) if fused.screened is None else fused.screened)
            pairs, dropped = ([p for i, p in enumerate(pairs) if i in screened],
                              [p for i, p in enumerate(pairs) if i not in screened])
        matches = matches.top(max_matches)
        pose, F, F_inliers = None, None, None
        with timer("pose"):
            if K0 is not None:
                pose = pose_at_size(matches, image0.shape, image1.shape, K0, K1, size,
                                    estimator, estimator_threshold)
            else:
                F, F_inliers = estimate_fundamental(matches.points0, matches.points1,
                                                    estimator_threshold, estimator=estimator)
        settings = {"area": area, "matcher": matcher_name, "size": size, "max_matches": max_matches,
                    "matcher_conf": dict(pm.conf), "estimator": estimator,
                    "estimator_threshold": estimator_threshold}
        return MatchResult(matches=matches, areas=tuple(records), pose=pose, F=F,
                           F_inliers=None if F is None else np.asarray(F_inliers, dtype=bool),
                           fallback_used=fallback, n_area_pairs=n_pairs,
                           area_pairs=tuple(pairs), screened_out=tuple(dropped),
                           timings=dict(timer.timings),
                           cache_hits=hits, settings=settings)


def match_whole(pm, image0: np.ndarray, image1: np.ndarray, size: int) -> Matches:
    """Plain matching: both images resized to longer side ``size``, matches in original pixels."""
    a, s0 = resize_longer(image0, size)
    b, s1 = resize_longer(image1, size)
    m = pm.match(a, b)
    return m.transformed(scale0=1 / s0, offset0=0.5 / s0 - 0.5, scale1=1 / s1, offset1=0.5 / s1 - 0.5)


def pose_at_size(matches: Matches, shape0, shape1, K0, K1, size: int, estimator: str = "opencv",
                 threshold_px: float | None = None) -> Pose | None:
    """The pose protocol: matches and K brought to the frame whose longer side is ``size``,
    so that the estimator's threshold is in pixels of the point matcher's resolution."""
    s0, s1 = longer_side_scale(shape0, size), longer_side_scale(shape1, size)
    p0 = (matches.points0 + 0.5) * s0 - 0.5
    p1 = (matches.points1 + 0.5) * s1 - 0.5
    return estimate_pose(p0, p1, scale_intrinsics(K0, s0), scale_intrinsics(K1, s1),
                         threshold_px, estimator=estimator)


def match(image0: np.ndarray, image1: np.ndarray, area: str = "dmesa", matcher: str = "xfeat_star",
          K0=None, K1=None, device="auto", cache: Cache | NullCache | None = None,
          **settings) -> MatchResult:
    """One-call form of :meth:`Pipeline.match` (models are still loaded once per process)."""
    return Pipeline(device=device, cache=cache).match(image0, image1, area=area, matcher=matcher,
                                                     K0=K0, K1=K1, **settings)
