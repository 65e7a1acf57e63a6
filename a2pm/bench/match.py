"""``a2pm bench match``: plain matching against the A2PM pipeline on the same pairs.

Both run in the same process on the same decoded images, each pair in three states:

- images seen (the warm keys: ``a2pm_seconds_per_pair``, ``plain_seconds_per_pair``,
  ``ratio``, ``stages``): every image's own products (segmentation, descriptor maps, the
  whole-image features, the shared crop levels) computed first, as for a service or an
  SfM run that has seen the images in other pairs; the pair itself is new;
- the same pair again (``repeat_*``): its matches come from the cache;
- with ``cold=True``, never seen (``cold_*``): the cache emptied before each call, so both
  segmentations, descriptor maps and features are computed; the models stay loaded (a
  running service).

``cache_bytes_per_image``: the cache's bytes on disk an image once its own products are in
(every route's); ``max_rss_bytes``: the process's peak resident memory.  Each route's
seconds per stage are kept for plain and A2PM (``plain_stages``, ``stages``,
``cold_stages``, ``cold_plain_stages``), decoding the two files too
(``decode_seconds_per_pair``).  "Plain" is the pipeline with ``area="none"``: the same
output (matches, and F since no K is given), so the ratio compares like with like; the
bare matcher call is reported beside it.  ``crop_features="both"`` times the area crops
extracted anew and taken from the images' shared features in the same loops (``routes``).

With ``area="mesa"`` the area matchers are also timed alone, MESA against DMESA
on the same pairs and graphs in the same run (paper: MESA 4.7x slower; target
<= 3x), and MESA once more without ABN pruning, to count the similarity
evaluations that pruning saves.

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
                cold: bool = False, crop_keypoints="default",
                crop_features: str | None = None) -> dict:
    """Plain against A2PM in one process.  ``crop_keypoints``: the fusion's crop keypoints
    (``"default"``: its default; None: the whole budget); for a LightGlue matcher whose
    crops get fewer, A2PM with the whole crop budget is timed too (``whole_budget_*``).
    ``crop_features``: the fusion's (None: its default; ``"both"``: A2PM timed with
    ``"extract"`` and with ``"shared"`` in the same loops, ``routes``).  Pairs with
    intrinsics are pose requests for plain and A2PM alike (``area="auto"`` reads the
    whole-image pose's rotation from them)."""
    from ..fusion import default_conf as fusion_defaults
    from ..fusion.matching import crop_features_of
    from ..pipeline import match_whole

    pairs = [p for s in find_sets(data) for p in s.pairs][:limit]
    images, decode = [], []
    for p in pairs:  # decoding, timed once a pair (the files as the OS caches them)
        t0 = time.perf_counter()
        images.append((_load(p, "image0"), _load(p, "image1")))
        decode.append(time.perf_counter() - t0)
    intrinsics = {id(a): {} if p.K0 is None else {"K0": p.K0, "K1": p.K1}
                  for p, (a, _) in zip(pairs, images)}
    pm = get_matcher(matcher, device=device)
    fusion_conf = {} if max_areas is None else {"max_areas": max_areas}
    if crop_keypoints != "default":
        fusion_conf["crop_keypoints"] = crop_keypoints
    crop_kp = fusion_conf.get("crop_keypoints", fusion_defaults["crop_keypoints"])
    whole_too = (crop_kp is not None and pm.quadratic_in_keypoints
                 and crop_kp < pm.conf["max_keypoints"])
    mesa_conf = {} if mesa_similarity is None else {"similarity": mesa_similarity}
    area_conf = mesa_conf if area == "mesa" else None
    modes = ([crop_features_of(pm, fusion_defaults["crop_features"])] if crop_features is None
             else ["extract", "shared"] if crop_features == "both" else [crop_features])
    routes = {mode: {**fusion_conf, "crop_features": mode} for mode in modes}
    if whole_too:
        routes["whole_budget"] = {**routes[modes[0]], "crop_keypoints": None}
    bench = _Bench(device, images, intrinsics, matcher, area, size, area_conf)
    calls = {"plain": bench.plain,
             **{name: bench.a2pm(name, conf) for name, conf in routes.items()}}
    confs = list(routes.values())
    for a, b in images[:1]:  # models loaded (not timed), then a fresh cache
        match_whole(pm, a, b, size)
        for call in calls.values():
            call(a, b)
    seen, again = defaultdict(list), defaultdict(list)
    for _ in range(repeats):
        for a, b in images:  # the bare matcher: no cache, each image extracted
            t0 = time.perf_counter()
            match_whole(pm, a, b, size)
            seen["matcher"].append(time.perf_counter() - t0)
        for name, call in calls.items():
            # every image's own products, no pair's matches (a route must not find the
            # whole-image matches another route made of the same pair)
            bench.fresh(confs)
            per_image = bench.cache_bytes_per_image()
            for a, b in images:
                seen[name].append(bench.timed(call, a, b, "seen"))
                again[name].append(bench.timed(call, a, b, "repeat"))  # its matches cached
    main = modes[0]
    p, f = _mean(seen["plain"]), _mean(seen[main])
    out = {"plain_seconds_per_pair": p, "a2pm_seconds_per_pair": f, "ratio": f / p,
           "decode_seconds_per_pair": _mean(decode),
           "area_seconds_per_pair": bench.stage_mean(main, "seen", "area_matching"),
           "stages": bench.stages(main, "seen"), "plain_stages": bench.stages("plain", "seen"),
           "repeat_seconds_per_pair": _mean(again[main]),
           "repeat_plain_seconds_per_pair": _mean(again["plain"]),
           "repeat_ratio": _mean(again[main]) / _mean(seen[main]),
           "n_pairs": len(images), "matcher": matcher, "area": area, "size": size,
           "matcher_seconds_per_pair": _mean(seen["matcher"]),
           "crop_features": main, "max_areas": fusion_conf.get("max_areas",
                                                               fusion_defaults["max_areas"]),
           "crop_keypoints": crop_kp, **bench.area_counts(main),
           "cache_bytes_per_image": per_image}
    if whole_too:
        out.update(whole_budget_seconds_per_pair=_mean(seen["whole_budget"]),
                   whole_budget_ratio=_mean(seen["whole_budget"]) / p)
    if area == "mesa":
        out.update(_mesa_against_dmesa(bench.pipeline, images, repeats, mesa_conf))
    out["cache"] = bench.pipeline.cache.stats()
    if cold:
        cold_s = bench.cold({name: calls[name] for name in ("plain", *modes)}, repeats)
        cp = _mean(cold_s["plain"])
        out.update(cold_seconds_per_pair=_mean(cold_s[main]), cold_plain_seconds_per_pair=cp,
                   cold_ratio=_mean(cold_s[main]) / cp, cold_stages=bench.stages(main, "cold"),
                   cold_plain_stages=bench.stages("plain", "cold"),
                   seen_over_cold=f / _mean(cold_s[main]))
    out["routes"] = {mode: {
        "seconds_per_pair": _mean(seen[mode]), "ratio": _mean(seen[mode]) / p,
        "repeat_seconds_per_pair": _mean(again[mode]), "stages": bench.stages(mode, "seen"),
        **({"cold_seconds_per_pair": _mean(cold_s[mode]),
            "cold_ratio": _mean(cold_s[mode]) / _mean(cold_s["plain"]),
            "cold_stages": bench.stages(mode, "cold")} if cold else {})}
        for mode in modes}
    out["max_rss_bytes"] = _max_rss()
    bench.close()
    return out


def _max_rss() -> int:
    """This process's peak resident memory in bytes (Linux reports kilobytes)."""
    import resource
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else 0.0


class _Bench:
    """The pipeline of one bench run on a scratch cache, its calls, and their stages."""

    def __init__(self, device, images, intrinsics, matcher, area, size, area_conf):
        from ..pipeline import Pipeline
        self.images, self.intrinsics = images, intrinsics
        self.matcher, self.area, self.size, self.area_conf = matcher, area, size, area_conf
        self._scratch = tempfile.TemporaryDirectory(prefix="a2pm-bench-")
        self.pipeline = Pipeline(device=device, cache=Cache(self._scratch.name))
        self._stages: dict = defaultdict(lambda: defaultdict(list))
        self._calls: dict = defaultdict(int)
        self._counts: dict = defaultdict(list)

    def plain(self, a, b):
        r = self.pipeline.match(a, b, area="none", matcher=self.matcher, size=self.size,
                                **self.intrinsics[id(a)])
        return "plain", r

    def a2pm(self, name: str, fusion_conf: dict):
        """The A2PM call of route ``name`` (its stages kept under that name)."""
        def call(a, b):
            r = self.pipeline.match(a, b, area=self.area, matcher=self.matcher, size=self.size,
                                    fusion_conf=fusion_conf, area_conf=self.area_conf,
                                    **self.intrinsics[id(a)])
            return name, r
        return call

    def timed(self, call, a, b, regime: str) -> float:
        """Seconds of ``call(a, b)``; its stages kept under ``regime`` (seen, repeat, cold)."""
        t0 = time.perf_counter()
        name, r = call(a, b)
        seconds = time.perf_counter() - t0
        self._calls[(name, regime)] += 1
        for stage, v in r.timings.items():
            self._stages[(name, regime)][stage].append(v)
        if regime == "seen":
            self._counts[name].append((r.n_area_pairs, len(r.areas), r.area_used != "none"))
        return seconds

    def fresh(self, fusion_confs) -> None:
        """An empty cache, then every image's own products (segmentation, descriptor maps,
        whole-image features, shared crop levels) computed: "images seen, pair new"."""
        self.pipeline.cache.clear()
        prep_area = "dmesa" if self.area == "auto" else self.area
        for image in {id(x): x for pair in self.images for x in pair}.values():
            self.pipeline.prepare(image, "none", matcher=self.matcher, size=self.size)
            for conf in fusion_confs:
                self.pipeline.prepare(image, prep_area, area_conf=self.area_conf,
                                      matcher=self.matcher, size=self.size, fusion_conf=conf)

    def cache_bytes_per_image(self) -> float:
        """The cache's bytes on disk over the distinct images (after :meth:`fresh`: each
        image's own products, for every route)."""
        n = len({id(x) for pair in self.images for x in pair})
        return self.pipeline.cache.stats()["disk_bytes"] / max(1, n)

    def cold(self, calls: dict, repeats: int) -> dict:
        """Each call on each pair never seen: the cache emptied first (models loaded)."""
        out = defaultdict(list)
        for _ in range(repeats):
            for a, b in self.images:
                for name, call in calls.items():
                    self.pipeline.cache.clear()
                    out[name].append(self.timed(call, a, b, "cold"))
        return out

    def stages(self, name: str, regime: str) -> dict:
        """Seconds per call of each stage (a stage some calls skip counts 0 for them)."""
        got, n = self._stages[(name, regime)], max(1, self._calls[(name, regime)])
        return {k: float(np.sum(v) / n) for k, v in got.items()}

    def stage_mean(self, name: str, regime: str, stage: str) -> float:
        return self.stages(name, regime).get(stage, 0.0)

    def area_counts(self, name: str) -> dict:
        counts = self._counts[name]
        return {"area_pairs_found_per_pair": _mean([n for n, _, _ in counts]),
                "area_pairs_matched_per_pair": _mean([k for _, k, _ in counts]),
                "areas_share": _mean([ran for _, _, ran in counts])}

    def close(self) -> None:
        self.pipeline.cache.close()
        self._scratch.cleanup()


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
