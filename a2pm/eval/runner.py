"""Run a point matcher over an evaluation set and collect per-pair metrics.

The protocol: each image is resized so that its longer side is ``size`` pixels
(K scaled with it), matched, and judged against its kind's ground truth (see
:mod:`a2pm.eval.metrics`).  ``seconds_per_pair`` times the matching alone
(images decoded and resized beforehand, models loaded and warmed up by one
untimed pair), so that it measures the method, not the disk.
"""

from __future__ import annotations

import time
import cv2
import numpy as np
from tqdm import tqdm

from ..errors import ConfigError, DataError, InputError
from ..geometry import check_estimator
from ..image_io import longer_side_scale, read_image
from ..point_matchers import PointMatcher
from .datasets import EvalSet, Pair
from .metrics import area_metrics, pair_metrics, summarize

__all__ = ["AREA_METHODS", "evaluate_set"]

#: area methods the evaluation accepts
AREA_METHODS = ("none", "dmesa", "mesa", "auto")


def check_eval_args(area: str, size: int, estimator: str = "opencv",
                    estimator_threshold: float | None = None) -> None:
    check_estimator(estimator, estimator_threshold)
    if area not in AREA_METHODS:
        raise ConfigError(f"unknown area method '{area}'; allowed: {', '.join(AREA_METHODS)}",
                          field="area")
    if not isinstance(size, int) or size <= 0:
        raise ConfigError(f"size must be a positive number of pixels, got {size}", field="size")


def _load(pair: Pair, key: str) -> np.ndarray:
    try:
        return read_image(getattr(pair, key), field=key)
    except InputError as exc:
        raise DataError(f"pair {pair.id}: {exc.message}", field=key) from None


def _load_depth(pair: Pair) -> np.ndarray | None:
    if pair.depth0 is None:
        return None
    depth = cv2.imread(str(pair.depth0), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise DataError(f"pair {pair.id}: cannot read depth map {pair.depth0}", field="depth0")
    return depth


def evaluate_set(evalset: EvalSet, matcher: PointMatcher, size: int = 640, area: str = "none",
                 progress: bool = True, pipeline=None, estimator: str = "opencv",
                 estimator_threshold: float | None = None, auto_conf=None,
                 area_conf: dict | None = None, segmenter_conf: dict | None = None,
                 fusion_conf: dict | None = None) -> dict:
    """Evaluate ``matcher`` (alone, or inside ``area`` pairs) on every pair of ``evalset``.

    ``pipeline``: the :class:`a2pm.pipeline.Pipeline` to run area methods with (its
    cache is reused across sets); built on demand when ``area`` is not ``"none"``.
    ``seconds`` per pair: models warm; for area methods the two segmentations are
    computed (or fetched from the cache) before the clock starts, with the area
    matcher's per-image products (:meth:`a2pm.pipeline.Pipeline.prepare`).
    ``estimator`` / ``estimator_threshold``: the robust estimator of the judged model
    (:mod:`a2pm.geometry`), the same for plain and A2PM matches.
    ``area="auto"``: the pipeline decides per pair (:mod:`a2pm.auto_area`, ``auto_conf``);
    nothing is prepared before the clock (an image is segmented the first time a pair of it
    runs the areas, within that pair's seconds; later pairs find it cached), and each row
    says what ran (``area_used``) and why (``auto_reason``).  Plain rows carry the same
    figures of the whole-image match (``evidence``), the rule's input.
    ``area_conf``: the area matcher's overrides, ``fusion_conf`` the fusion's (each
    recorded in the result when given).
    ``segmenter_conf``: the segmenter's settings for area methods (a preset and/or
    overrides, :mod:`a2pm.segmentation`); None: its defaults.
    """
    check_eval_args(area, size, estimator, estimator_threshold)
    from ..auto_area import evidence, make_auto_conf
    from ..pipeline import Pipeline, match_whole  # the pipeline imports every model
    from ..segmentation import get_segmenter

    auto = make_auto_conf(auto_conf)

    if area != "none" and pipeline is None:
        pipeline = Pipeline(device=matcher.device)
    segmenter = None  # built here too: its settings checked before any work, then recorded
    if area != "none":
        # the settings the pipeline segments with for this matcher (its CPU preset), named
        # here so that the untimed prepare below caches the segmentation the match uses
        segmenter_conf = pipeline.segmenter_conf_for(matcher.name, dict(matcher.conf),
                                                     segmenter_conf)
        segmenter = get_segmenter(pipeline.conf["segmenter"], segmenter_conf, pipeline.device)

    def run(image0, image1, pair):
        if area == "none":
            return match_whole(matcher, image0, image1, size)
        K = {"K0": pair.K0, "K1": pair.K1} if area == "auto" else {}  # the rule's rotation
        return pipeline.match(image0, image1, area=area, matcher=matcher.name, size=size, **K,
                              matcher_conf=dict(matcher.conf), area_conf=area_conf,
                              segmenter_conf=segmenter_conf, fusion_conf=fusion_conf,
                              **({"auto_conf": auto_conf} if area == "auto" else {}))

    rows = []
    warmed = False
    bar = tqdm(evalset.pairs, desc=f"{evalset.name} {area}+{matcher.name}@{size}", unit="pair",
               disable=None if progress else True, leave=False, dynamic_ncols=True)
    for pair in bar:
        image0, image1 = _load(pair, "image0"), _load(pair, "image1")
        if not warmed:  # model loading is not part of the method's time
            run(image0, image1, pair)
            warmed = True
        if area not in ("none", "auto"):  # per-image products (segmentation, descriptor
            # maps) are cached before the clock starts, as for a service that saw the
            # images before: they cost once per image
            for image in (image0, image1):
                pipeline.prepare(image, area, area_conf, segmenter_conf=segmenter_conf)
        t0 = time.perf_counter()
        result = run(image0, image1, pair)
        seconds = time.perf_counter() - t0
        matches = result if area == "none" else result.matches
        s0, s1 = longer_side_scale(image0.shape, size), longer_side_scale(image1.shape, size)
        depth0 = _load_depth(pair)
        row = {"id": pair.id, "source": pair.source, "n_matches": len(matches), "seconds": seconds}
        row.update(pair_metrics(pair, matches, s0, s1, image0.shape[1::-1], depth0,
                                estimator, estimator_threshold))
        if area == "none":
            row["evidence"] = evidence(matches, image0.shape, image1.shape, size, auto,
                                       pair.K0, pair.K1)
        elif area == "auto":
            row["area_used"], row["auto_reason"] = result.area_used, result.auto_reason
        if area != "none" and result.area_used != "none":
            row.update(area_metrics(pair, result.areas, image0.shape, image1.shape, depth0,
                                    proposals=result.area_pairs, fallback=result.fallback_used,
                                    screened_out=result.screened_out))
        rows.append(row)
    bar.close()
    return {
        "data": str(evalset.root),
        "kind": evalset.kind,
        "matcher": matcher.name,
        "area": area,
        **({"area_conf": dict(area_conf)} if area_conf else {}),
        **({"fusion_conf": dict(fusion_conf)} if fusion_conf else {}),
        "size": size,
        "estimator": estimator,
        "estimator_threshold": estimator_threshold,
        **({"segmenter": segmenter.describe()} if segmenter is not None else {}),
        "n_pairs": len(rows),
        "seconds_per_pair": float(np.mean([r["seconds"] for r in rows])),
        "summary": summarize(evalset.kind, rows, evalset.has_depth),
        "pairs": rows,
    }
