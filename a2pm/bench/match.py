"""``a2pm bench match``: plain matching against the A2PM pipeline on the same pairs, warm.

Both run in the same process on the same decoded images.  The pipeline runs
every pair once untimed first, so that its caches (segmentations, dense
descriptor maps) are warm and its models loaded: what is timed is the steady
state of a service that has seen the images before.  "Plain" is the pipeline with
``area="none"``: the same output (matches, and F since no K is given), so the
ratio compares like with like; the bare matcher call is reported beside it.

With ``area="mesa"`` the area matchers are also timed alone, MESA against DMESA
on the same pairs and graphs in the same run (paper: MESA 4.7x slower; target
<= 3x), and MESA once more without ABN pruning, to count the similarity
evaluations that pruning saves.

With ``cold=True`` every pair is also timed never seen (``cold_seconds_per_pair``): the
cache is emptied before each call, so both segmentations, both descriptor maps and the
sparse matchers' features are computed, as for a localization query; the models stay
loaded (a running service).  Plain matching is timed the same way
(``cold_plain_seconds_per_pair``, the sparse matchers' features computed), and
``cold_stages`` splits the A2PM call.  The warm keys are unchanged.

For a LightGlue matcher (``quadratic_in_keypoints``) whose area crops get fewer keypoints
than its ``max_keypoints`` (the fusion's ``crop_keypoints``), A2PM is also timed with the crops' whole
budget in the same loop (``whole_budget_seconds_per_pair``, ``whole_budget_ratio``), so the
saving of the budget is a ratio in one run.
"""

from __future__ import annotations

import tempfile
import time
from collections import defaultdict

import numpy as np

from ..cache import Cache
from ..eval.datasets import find_sets
from ..eval.runner import _load
from ..point_matchers import get_matcher

__all__ = ["bench_match"]


def bench_match(data: str, matcher: str = "xfeat_star", area: str = "dmesa", size: int = 640,
                limit: int | None = None, device="auto", repeats: int = 1,
                max_areas: int | None = None, mesa_similarity: str | None = None,
                cold: bool = False, crop_keypoints="default") -> dict:
    """Plain against A2PM, warm, in one process.  ``crop_keypoints``: the fusion's crop
    keypoints (``"default"``: its default; None: the whole budget); for a LightGlue matcher
    whose crops get fewer, A2PM with the whole crop budget is timed too (``whole_budget_*``).
    Pairs with intrinsics are pose requests for plain and A2PM alike (``area="auto"`` reads
    the whole-image pose's rotation from them)."""
    from ..fusion import default_conf as fusion_defaults
    from ..pipeline import Pipeline, match_whole

    pairs = [p for s in find_sets(data) for p in s.pairs][:limit]
    images = [(_load(p, "image0"), _load(p, "image1")) for p in pairs]
    intrinsics = {id(a): {} if p.K0 is None else {"K0": p.K0, "K1": p.K1}
                  for p, (a, _) in zip(pairs, images)}
    pm = get_matcher(matcher, device=device)
    # a real cache in a scratch folder: warm requests are served from its memory LRU
    scratch = tempfile.TemporaryDirectory(prefix="a2pm-bench-")
    pipeline = Pipeline(device=device, cache=Cache(scratch.name))
    fusion_conf = {} if max_areas is None else {"max_areas": max_areas}
    if crop_keypoints != "default":
        fusion_conf["crop_keypoints"] = crop_keypoints
    crop_kp = fusion_conf.get("crop_keypoints", fusion_defaults["crop_keypoints"])
    whole_too = (crop_kp is not None and pm.quadratic_in_keypoints
                 and crop_kp < pm.conf["max_keypoints"])
    mesa_conf = {} if mesa_similarity is None else {"similarity": mesa_similarity}
    area_conf = mesa_conf if area == "mesa" else None

    def plain_match(a, b):
        return pipeline.match(a, b, area="none", matcher=matcher, size=size, **intrinsics[id(a)])

    def a2pm(a, b):
        return pipeline.match(a, b, area=area, matcher=matcher, size=size, fusion_conf=fusion_conf,
                              area_conf=area_conf, **intrinsics[id(a)])

    def a2pm_whole_budget(a, b):
        return pipeline.match(a, b, area=area, matcher=matcher, size=size, area_conf=area_conf,
                              fusion_conf={**fusion_conf, "crop_keypoints": None},
                              **intrinsics[id(a)])

    for a, b in images:  # warm: models, caches
        match_whole(pm, a, b, size)
        a2pm(a, b)
        if whole_too:
            a2pm_whole_budget(a, b)
    bare, plain, full, area_s, n_areas, whole = [], [], [], [], [], []
    stages: dict[str, list[float]] = defaultdict(list)
    for _ in range(repeats):
        for a, b in images:
            t0 = time.perf_counter()
            match_whole(pm, a, b, size)
            bare.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            plain_match(a, b)
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = a2pm(a, b)
            full.append(time.perf_counter() - t0)
            n_areas.append((r.n_area_pairs, len(r.areas), r.area_used != "none"))
            for k, v in r.timings.items():
                stages[k].append(v)
            area_s.append(r.timings.get("area_matching", 0.0))
            if whole_too:
                t0 = time.perf_counter()
                a2pm_whole_budget(a, b)
                whole.append(time.perf_counter() - t0)
    p, f = float(np.mean(plain)), float(np.mean(full))
    if whole_too:
        extra_whole = {"whole_budget_seconds_per_pair": float(np.mean(whole)),
                       "whole_budget_ratio": float(np.mean(whole)) / p}
    else:
        extra_whole = {}
    extra = _mesa_against_dmesa(pipeline, images, repeats, mesa_conf) if area == "mesa" else {}
    stats = pipeline.cache.stats()
    if cold:
        extra.update(_cold(pipeline, images, repeats, plain_match, a2pm))
    pipeline.cache.close()
    scratch.cleanup()
    return {"plain_seconds_per_pair": p, "a2pm_seconds_per_pair": f, "ratio": f / p,
            "area_seconds_per_pair": float(np.mean(area_s)),
            "stages": {k: float(np.sum(v) / len(full)) for k, v in stages.items()},
            "n_pairs": len(images), "matcher": matcher, "area": area, "size": size,
            "matcher_seconds_per_pair": float(np.mean(bare)),
            "area_pairs_found_per_pair": float(np.mean([n for n, _, _ in n_areas])),
            "area_pairs_matched_per_pair": float(np.mean([k for _, k, _ in n_areas])),
            "areas_share": float(np.mean([ran for _, _, ran in n_areas])),
            "max_areas": fusion_conf.get("max_areas", fusion_defaults["max_areas"]),
            "crop_keypoints": crop_kp, "cache": stats, **extra_whole, **extra}


def _cold(pipeline, images, repeats: int, plain_match, a2pm) -> dict:
    """Each pair as never seen: the cache emptied before each timed call (models loaded)."""
    plain, full = [], []
    stages: dict[str, list[float]] = defaultdict(list)
    for _ in range(repeats):
        for a, b in images:
            pipeline.cache.clear()
            t0 = time.perf_counter()
            plain_match(a, b)
            plain.append(time.perf_counter() - t0)
            pipeline.cache.clear()
            t0 = time.perf_counter()
            r = a2pm(a, b)
            full.append(time.perf_counter() - t0)
            for k, v in r.timings.items():
                stages[k].append(v)
    p, f = float(np.mean(plain)), float(np.mean(full))
    return {"cold_seconds_per_pair": f, "cold_plain_seconds_per_pair": p, "cold_ratio": f / p,
            "cold_stages": {k: float(np.sum(v) / len(full)) for k, v in stages.items()}}


def _mesa_against_dmesa(pipeline, images, repeats: int, mesa_conf: dict) -> dict:
    """Area matching alone (warm caches, graphs built): MESA, DMESA, MESA without pruning."""
    runs = {"mesa": ("mesa", mesa_conf or None), "dmesa": ("dmesa", None),
            "unpruned": ("mesa", {**mesa_conf, "prune": False})}
    seconds: dict[str, list[float]] = defaultdict(list)
    counts: dict[str, list[dict]] = defaultdict(list)
    for _ in range(repeats):
        for a, b in images:
            g0, _ = pipeline.graph(a)
            g1, _ = pipeline.graph(b)
            for key, (name, conf) in runs.items():
                am = pipeline.area_matcher(name, conf)
                am.prepare(a), am.prepare(b)
                tally: dict[str, int] = {}
                t0 = time.perf_counter()
                am.match_areas(a, b, g0, g1, counts=tally)
                seconds[key].append(time.perf_counter() - t0)
                counts[key].append(tally)

    def mean_count(key, field):
        return float(np.mean([c[field] for c in counts[key]]))

    mesa, dmesa = float(np.mean(seconds["mesa"])), float(np.mean(seconds["dmesa"]))
    return {"mesa_area_seconds_per_pair": mesa, "dmesa_area_seconds_per_pair": dmesa,
            "mesa_over_dmesa": mesa / dmesa,
            "mesa_unpruned_area_seconds_per_pair": float(np.mean(seconds["unpruned"])),
            "similarity_evaluations": mean_count("mesa", "similarity_evaluations"),
            "similarity_evaluations_unpruned": mean_count("unpruned", "similarity_evaluations"),
            "similarity_pruned": mean_count("mesa", "similarity_pruned"),
            "mesa_areas_per_pair": mean_count("mesa", "matches"),
            "mesa_similarity": pipeline.area_matcher("mesa", mesa_conf or None).conf["similarity"]}
