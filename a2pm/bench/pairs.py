"""``a2pm bench pairs``: exhaustive pair matching with and without the per-image cache.

The same decoded images, the same pairs, the same process, models loaded
(one untimed match first).  "cached": a fresh content-addressed cache, so each
image's features are extracted once (M extractions for N pairs); "uncached":
no cache, so every pair extracts both of its images (2N extractions).  What is
timed is :meth:`a2pm.pipeline.Pipeline.match` over all pairs, as ``a2pm
match-pairs`` runs it.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ..cache import Cache
from ..image_io import read_image
from ..sfm.pairs import exhaustive_pairs, list_images

__all__ = ["bench_pairs"]


def bench_pairs(images_dir: str, matcher: str | None = None, area: str = "none",
                size: int | None = None, max_keypoints: int | None = None,
                limit: int | None = None, device="auto") -> dict:
    """Matcher, size and keypoints default to ``a2pm sfm``'s (:data:`a2pm.sfm.default_conf`)."""
    from ..pipeline import Pipeline
    from ..sfm.run import resolve_conf

    conf = resolve_conf(None, matcher=matcher, size=size)
    matcher_conf = dict(conf["matcher_conf"])
    if max_keypoints is not None:
        matcher_conf["max_keypoints"] = max_keypoints
    names = list_images(images_dir)[:limit]
    pairs = exhaustive_pairs(names)
    decoded = {n: read_image(Path(images_dir) / n) for n in names}
    matcher, size = conf["matcher"], conf["size"]
    options = {"area": area, "matcher": matcher, "size": size, "matcher_conf": matcher_conf}
    warm = Pipeline(device=device, cache=Cache.disabled())
    warm.match(decoded[names[0]], decoded[names[1]], **options)  # load the models
    out = {"images": len(names), "pairs": len(pairs), "matcher": matcher, "area": area,
           "size": size, "matcher_conf": matcher_conf}
    with tempfile.TemporaryDirectory(prefix="a2pm-bench-pairs-") as scratch:
        for label, cache in (("cached", Cache(scratch)), ("uncached", Cache.disabled())):
            pipeline = Pipeline(device=device, cache=cache)
            pm = pipeline._part("matcher", matcher, matcher_conf)
            t0 = time.perf_counter()
            n_matches = 0
            for a, b in pairs:
                n_matches += len(pipeline.match(decoded[a], decoded[b], **options).matches)
            seconds = time.perf_counter() - t0
            out[label] = {"seconds": seconds, "pairs_per_second": len(pairs) / seconds,
                          "extractions": pm.feature_stats["extractions"],
                          "feature_hits": pm.feature_stats["hits"],
                          "mean_matches": n_matches / len(pairs)}
            cache.close()
    out["speedup"] = out["cached"]["pairs_per_second"] / out["uncached"]["pairs_per_second"]
    return out
