"""Run a point matcher over an evaluation set and collect per-pair metrics.

The protocol: each image is resized so that its longer side is ``size`` pixels
(K scaled with it), matched, and judged against its kind's ground truth (see
:mod:`a2pm.eval.metrics`).  ``seconds_per_pair`` times the matching alone
(images decoded and resized beforehand, models loaded and warmed up by one
untimed pair), so that it measures the method, not the disk.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import cv2
import numpy as np
from tqdm import tqdm

from ..errors import ConfigError, DataError, InputError
from ..image_io import read_image, resize_longer
from ..point_matchers import Matches, PointMatcher
from .datasets import EvalSet, Pair
from .metrics import pair_metrics, summarize

__all__ = ["AREA_METHODS", "evaluate_set", "json_safe"]

#: area methods the evaluation accepts; later issues add "dmesa" and "mesa"
AREA_METHODS = ("none",)


def check_eval_args(area: str, size: int) -> None:
    if area not in AREA_METHODS:
        raise ConfigError(f"unknown area method '{area}'; allowed: {', '.join(AREA_METHODS)}",
                          field="area")
    if not isinstance(size, int) or size <= 0:
        raise ConfigError(f"size must be a positive number of pixels, got {size}", field="size")


def _load(pair: Pair, key: str, size: int):
    try:
        image = read_image(getattr(pair, key), field=key)
    except InputError as exc:
        raise DataError(f"pair {pair.id}: {exc.message}", field=key) from None
    resized, scale = resize_longer(image, size)
    return image, resized, scale


def _load_depth(pair: Pair) -> np.ndarray | None:
    if pair.depth0 is None:
        return None
    depth = cv2.imread(str(pair.depth0), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise DataError(f"pair {pair.id}: cannot read depth map {pair.depth0}", field="depth0")
    return depth


def json_safe(value):
    """Replace non-finite floats by None, recursively (strict JSON has no Infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


def evaluate_set(evalset: EvalSet, matcher: PointMatcher, size: int = 640, area: str = "none",
                 progress: bool = True, match_fn: Callable | None = None) -> dict:
    """Evaluate ``matcher`` on every pair of ``evalset``; returns the result document."""
    check_eval_args(area, size)
    match_fn = match_fn or matcher.match
    rows = []
    warmed = False
    bar = tqdm(evalset.pairs, desc=f"{evalset.name} {matcher.name}", unit="pair",
               disable=None if progress else True, leave=False, dynamic_ncols=True)
    for pair in bar:
        full0, img0, s0 = _load(pair, "image0", size)
        _, img1, s1 = _load(pair, "image1", size)
        if not warmed:
            match_fn(img0, img1)
            warmed = True
        t0 = time.perf_counter()
        matches: Matches = match_fn(img0, img1)
        seconds = time.perf_counter() - t0
        # back to pixels of the original images, where the ground truth lives
        matches = matches.transformed(scale0=1 / s0, offset0=0.5 / s0 - 0.5,
                                      scale1=1 / s1, offset1=0.5 / s1 - 0.5)
        h0, w0 = full0.shape[:2]
        row = {"id": pair.id, "source": pair.source, "n_matches": len(matches), "seconds": seconds}
        row.update(pair_metrics(pair, matches, s0, s1, (w0, h0), _load_depth(pair)))
        rows.append(row)
    bar.close()
    return {
        "data": str(evalset.root),
        "kind": evalset.kind,
        "matcher": matcher.name,
        "area": area,
        "size": size,
        "n_pairs": len(rows),
        "seconds_per_pair": float(np.mean([r["seconds"] for r in rows])),
        "summary": summarize(evalset.kind, rows, evalset.has_depth),
        "pairs": rows,
    }
