"""The settings of cropping and fusion, each default with its source."""

from __future__ import annotations

from types import MappingProxyType
from typing import Any, Mapping

from ..config import merge_conf
from ..errors import ConfigError

__all__ = ["default_conf", "make_conf"]

default_conf: Mapping[str, Any] = {
    # --- crop E -> C (SPEC 6) ---
    "size": 480,            # paper: PM input 480x480 ("small"); 640 is its "large" setting
    "aspect_ratio": 1.0,    # paper appendix "Area image cropping": r_a = W/H, usually 1 (square)
    "crop_scale": 1.2,      # reference code: an area is scaled by 1.2 before the aspect expansion
    "fit": "stretch",       # choice: a window clipped by the image border is resized to the PM size
                            # ("stretch", SPEC 6 literally) or resized keeping its aspect and
                            # zero-padded bottom/right ("pad", the reference code's padding modes)
    "max_zoom": 2.0,        # choice: a crop is magnified at most 2x (crop.crop_area; None: always
                            # `size`, SPEC 6).  indoor xfeat_lighterglue@640: a 50-200 px area
                            # blown up 3-5x to 640 gave the same AUC (AUC@10 63.1 full run vs
                            # 64.1 with the cap, same pairs) at a third of the crop matching time
                            # (issue 11's note)
    "crop_keypoints": 1024,  # choice (issue 13): for a matcher whose pair step is quadratic in
                            # keypoints (LightGlue's attention: quadratic_in_keypoints), a crop at
                            # the full PM size gets at most this many keypoints, a smaller crop
                            # (max_zoom) fewer in proportion to its pixels, at least 256 (None: the
                            # matcher's whole max_keypoints, SPEC 6).  DMESA@640, AUC@10 with the
                            # crops at 4096 / 2048 / 1024 keypoints, xfeat_lighterglue: rgbd 84.72
                            # / 84.42 / 84.20 with the crops' point matching 8.74 / 4.57 / 2.71 s
                            # a pair, indoor 64.45 / 63.73 / 64.51 (small crops: 1.68 / 1.78 /
                            # 1.35 s); aliked_lightglue at 2048 / 1024 / 512: rgbd 88.61 / 88.66 /
                            # 88.27 at 20.77 / 7.52 / 5.32 s (issue 13's note)
    "crop_features": "auto",  # choice (issue 36): "extract": each area crop is a new image for
                            # the point matcher (SPEC 6); "shared": a crop takes the keypoints of
                            # its image's features, extracted once per image and pyramid level
                            # and cached (fusion/shared.py); "auto": the matcher's own
                            # (PointMatcher.crop_features: "shared" for ALIKED+LightGlue, whose
                            # extraction is the cost; "extract" for the XFeat family, whose
                            # extraction is cheap and whose shared crops lost AUC@10 on indoor
                            # and temple; docs/performance.md, "Per-image work once")
    "shared_max_scale": 2.0,  # choice (issue 36): the finest pyramid level of shared crop
                            # features, times the image's own resolution (max_zoom caps it too,
                            # and fusion/shared.py's MAX_UPSAMPLED_PIXELS where it upsamples).
                            # Temple, DMESA+ALIKED-LG AUC@10: 84.54 at 1, 85.34 at 2 (85.08
                            # extracting each crop)
    "inside": "area",       # choice: keep matches inside the ORIGINAL area boxes ("area"; the
                            # reference code's reject_out_area_flag) or inside the crop windows ("crop")
    "max_areas": 2,         # choice: point-match at most this many area pairs (None: all); each crop
                            # costs about one whole-image match (fusion/select.py).  xfeat_star@640,
                            # AUC@10 rgbd / kitti: 2 areas 81.5 / 82.4 at 3.8 / 3.2 s per pair,
                            # 4 areas 81.0 / 83.3 at 6.1 / 4.5 s (plain 85.3 / 82.2), measured
                            # before the XFeat* half-pixel fix; after it, kitti@480 AUC@10 82.0 with
                            # 2 areas, 80.5 with 4
    "select_by": "support",  # choice (issue 11), "score": the area matcher's score; "support": the score times the
                            # share of the whole-image matches in either box whose partner lies
                            # in the other box ((both + 1) / (max(in0, in1) + 2); no matches in
                            # either box: 0.5).  A wrong pair puts its boxes on different things,
                            # so the whole-image matches leaving box0 land elsewhere (select.py)
    "min_support": 0.5,     # choice (issue 11): a proposal is dropped before selection when its
                            # support is below this or fewer than `min_joining` whole-image matches
                            # join its boxes (select.support_screen; None: no screen).  Indoor,
                            # DMESA + xfeat_lighterglue@640: raw proposals 0.54 right, passing
                            # 0.88, the same AUC (issue 11's note)
    "min_joining": 3,       # choice: see min_support
    "select_overlap": 0.5,  # choice: skip a pair whose box overlaps a better pair's box more (the
                            # intersection over the smaller box: nested areas crowd one spot)
    "batch_size": 8,        # choice: crops per matcher.match_batch call (memory bound, not a result)
    # --- GAM (SPEC 6, from SGAM) ---
    "min_matches": "auto",  # SPEC 6: more than 100 matches to fit F, set for dense matchers;
                            # "auto" (choice) scales it with the matcher (gam.match_thresholds):
                            # 100 for xfeat_star, 20-45 for sparse matchers on hard pairs
    "min_inliers": "auto",  # reference code: ... and more than 100 F inliers; "auto": 2/3 of the
                            # above
    "f_threshold_px": 1.0,  # SPEC 6: MAGSAC++ with 1 px, in full-image pixels
    "phi": 3.5,             # paper Table "Area matching": phi = 3.5 best; tau = phi * mean_i d_i
    "consistency": "global",  # choice: consistency of area i = median Sampson distance of its
                            # inliers under F_g, the F of the whole-image matches ("global"; F_g also
                            # screens the global matches in step 4; an F_g with no more inliers
                            # than min_inliers is weak, and the consensus F judges instead).  "consensus": F fitted on all
                            # fitted areas' inliers and the global matches together.  "median":
                            # median over the areas j of the mean Sampson distance of j's inliers
                            # under F_i; "mean" pools all areas' inliers under F_i (SPEC 6 step 3 /
                            # reference code literally), where one wrong area with many inliers sinks
                            # every area.  Why: an F_i from one 100-200 px area extrapolates badly, so
                            # "median"/"mean" dropped right areas and one lone kept area's F_i pulled
                            # in wrong global matches; area matches are ~5x denser per axis than
                            # whole-image ones, so in "consensus" they outvote the rest (KITTI
                            # xfeat_star@640 AUC@10: consensus 74.3, global 83.3, plain 82.2, before
                            # the XFeat* half-pixel fix)
    "screen_kept": False,   # option: a kept area's inliers must also lie within tau of F_g (or F_c).
                            # rgbd xfeat_star@480 AUC@10 71.4 -> 74.4 with it (plain 81.9); off by
                            # default because docs/results.md was measured without it
    "collect": "screened",  # step 4: "screened" adds the global matches within global_factor x
                            # the mean Sampson distance when the kept boxes cover <= occupancy
                            # (SPEC 6); "all" adds every global match and leaves them to the
                            # pose estimator
    # --- global match collection (SPEC 6 step 4) ---
    "occupancy": 0.6,       # paper "Match fusion": occupancy ratio 0.6
    "global_factor": 2.0,   # SPEC 6 / reference code: global matches within 2x the mean Sampson distance
    "global_size": 640,     # choice: whole-image PM input, longer side (SPEC 9: KITTI at 640)
    # --- output ---
    "dedup_px": 1.0,        # choice: matches whose points round to the same 1 px grid cell in both
                            # images are one match (overlapping areas); the most confident stays; 0 = off
}

_CHOICES = {"fit": ("stretch", "pad"), "crop_features": ("auto", "shared", "extract"),
            "inside": ("area", "crop"), "collect": ("screened", "all"),
            "select_by": ("score", "support"),
            "consistency": ("global", "consensus", "median", "mean")}
_AUTO = ("min_matches", "min_inliers")  # "auto" (gam.match_thresholds) or a whole number
_POSITIVE = ("size", "aspect_ratio", "shared_max_scale", "crop_scale", "batch_size", "f_threshold_px", "phi",
             "global_factor", "global_size")


def make_conf(overrides: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    """Merge ``overrides`` into :data:`default_conf` and validate the values."""
    overrides = dict(overrides or {})
    # "auto" or a whole number: checked below, not by merge_conf's type of the default
    free = {k: overrides.pop(k) for k in _AUTO if k in overrides}
    conf = dict(merge_conf(default_conf, overrides, owner="fusion"))
    conf.update(free)
    conf = MappingProxyType(conf)
    for key, allowed in _CHOICES.items():
        if conf[key] not in allowed:
            raise ConfigError(f"'{key}' must be one of {', '.join(allowed)}, got {conf[key]!r}",
                              field=key)
    for key in _POSITIVE:
        if not conf[key] > 0:
            raise ConfigError(f"'{key}' must be positive, got {conf[key]!r}", field=key)
    if conf["max_areas"] is not None and (isinstance(conf["max_areas"], bool)
                                          or not isinstance(conf["max_areas"], int)
                                          or conf["max_areas"] < 1):
        raise ConfigError(f"'max_areas' must be a positive whole number or None, got "
                          f"{conf['max_areas']!r}", field="max_areas")
    if conf["max_zoom"] is not None and not (isinstance(conf["max_zoom"], (int, float))
                                             and not isinstance(conf["max_zoom"], bool)
                                             and conf["max_zoom"] > 0):
        raise ConfigError(f"'max_zoom' must be a positive number or None, got {conf['max_zoom']!r}",
                          field="max_zoom")
    if conf["crop_keypoints"] is not None and (isinstance(conf["crop_keypoints"], bool)
                                               or not isinstance(conf["crop_keypoints"], int)
                                               or conf["crop_keypoints"] < 1):
        raise ConfigError(f"'crop_keypoints' must be a whole number of keypoints >= 1 or None, "
                          f"got {conf['crop_keypoints']!r}", field="crop_keypoints")
    if not 0.0 < conf["select_overlap"] <= 1.0:
        raise ConfigError(f"'select_overlap' must lie in (0, 1], got {conf['select_overlap']!r}",
                          field="select_overlap")
    for key in ("min_matches", "min_inliers"):
        if conf[key] != "auto" and (isinstance(conf[key], bool) or not isinstance(conf[key], int)
                                    or conf[key] < 0):
            raise ConfigError(f"'{key}' must be 'auto' or a whole number >= 0, got {conf[key]!r}",
                              field=key)
    for key in ("dedup_px",):
        if conf[key] < 0:
            raise ConfigError(f"'{key}' must not be negative, got {conf[key]!r}", field=key)
    if conf["min_support"] is not None and not 0.0 <= conf["min_support"] <= 1.0:
        raise ConfigError(f"'min_support' must lie in [0, 1] or be None, got "
                          f"{conf['min_support']!r}", field="min_support")
    if conf["min_joining"] is None or conf["min_joining"] < 0:
        raise ConfigError(f"'min_joining' must be a whole number >= 0, got "
                          f"{conf['min_joining']!r}", field="min_joining")
    if not 0.0 <= conf["occupancy"] <= 1.0:
        raise ConfigError(f"'occupancy' must lie in [0, 1], got {conf['occupancy']!r}",
                          field="occupancy")
    return conf
