"""GAM, geometric area matching (SGAM), with global match collection and the fallback.

Works on matches already in full-image pixels; see :class:`~a2pm.fusion.AreaFusion` for
the whole crop -> match -> fuse chain.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np

from ..errors import InputError
from ..geometry import estimate_fundamental, sampson_distance
from ..point_matchers.base import Matches
from ._conf import make_conf
from .boxes import occupancy, parse_area_pairs

log = logging.getLogger(__name__)

__all__ = ["AreaRecord", "FusionResult", "GlobalMatches", "geometric_area_matching",
           "dedupe_matches", "match_thresholds"]

#: global matches, or a callable computing them only when they are needed
GlobalMatches = Union[Matches, Callable[[], Matches], None]

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class AreaRecord:
    """What GAM did with one area pair.

    ``box0``/``box1``: the area boxes (clipped to the images when they were matched);
    ``status``: ``"kept"``; ``"inconsistent"`` (consistency > tau); ``"few_matches"``
    (<= min_matches inside the boxes); ``"no_model"`` (no F found); ``"few_inliers"``
    (<= min_inliers); ``"invalid_box"`` (degenerate box, not matched).
    ``n_matches``: matches inside the boxes; ``n_inliers``: F_i inliers (0 when no F was fitted);
    ``mean_sampson``: d_i, the inliers' mean Sampson distance under F_i (px), None when not
    fitted; ``consistency``: the area's geometric consistency (px), None when not fitted;
    ``window0``/``window1``: the crop windows in full-image pixels, when known; ``score``: the
    area matcher's score of the pair (e.g. DMESA's), when the pair carried one.
    """

    box0: Box
    box1: Box
    n_matches: int
    n_inliers: int
    kept: bool
    mean_sampson: float | None
    consistency: float | None
    status: str
    window0: tuple[int, int, int, int] | None = None
    window1: tuple[int, int, int, int] | None = None
    score: float | None = None

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class FusionResult:
    """The fused matches and how they came about.

    ``matches``: full-image pixels; ``areas``: one :class:`AreaRecord` per input pair, in
    order; ``tau``: the GAM threshold (px, None without a fitted area); ``fallback_used``:
    no area kept, ``matches`` are the global matches; ``global_collected``: global matches
    were screened (step 4) and ``n_global_added`` passed (counted before de-duplication);
    ``occupancy0``/``occupancy1``: share of each image covered by the kept boxes;
    ``screened``: the indices of the proposals that passed the support screen
    (:class:`~a2pm.fusion.AreaFusion`; None when GAM ran on its own).
    """

    matches: Matches
    areas: tuple[AreaRecord, ...]
    tau: float | None
    fallback_used: bool
    global_collected: bool
    n_global_added: int
    occupancy0: float
    occupancy1: float
    screened: tuple[int, ...] | None = None

    @property
    def kept(self) -> tuple[int, ...]:
        """Indices of the kept area pairs."""
        return tuple(i for i, a in enumerate(self.areas) if a.kept)

    def to_dict(self) -> dict:
        return {"n_matches": len(self.matches), "areas": [a.to_dict() for a in self.areas],
                "tau": self.tau, "fallback_used": self.fallback_used,
                "global_collected": self.global_collected, "n_global_added": self.n_global_added,
                "occupancy0": self.occupancy0, "occupancy1": self.occupancy1,
                "screened": None if self.screened is None else list(self.screened)}


def dedupe_matches(matches: Matches, grid_px: float = 1.0) -> Matches:
    """One match per cell of a ``grid_px`` grid in both images (rounded coordinates); the most
    confident of a cell stays, the order is kept.  ``grid_px <= 0`` leaves them as they are."""
    if grid_px <= 0 or len(matches) < 2:
        return matches
    keys = np.round(np.concatenate([matches.points0, matches.points1], axis=1) / grid_px)
    order = np.argsort(-matches.confidence, kind="stable")
    _, first = np.unique(keys[order].astype(np.int64), axis=0, return_index=True)
    keep = np.sort(order[first])
    return matches if len(keep) == len(matches) else matches.select(keep)


def _concat(parts: Sequence[Matches]) -> Matches:
    parts = [p for p in parts if len(p)]
    if not parts:
        return Matches.empty()
    return Matches(np.concatenate([p.points0 for p in parts]), np.concatenate([p.points1 for p in parts]),
                   np.concatenate([p.confidence for p in parts]))


def resolve_global(global_matches: GlobalMatches) -> Matches:
    g = global_matches() if callable(global_matches) else global_matches
    if g is None:
        return Matches.empty()
    if not isinstance(g, Matches):
        raise InputError(f"global matches must be Matches, got {type(g).__name__}",
                         field="global_matches")
    return g


def _consensus(inliers: Sequence[Matches], global_matches: Matches, thr: float,
               min_inliers: int = 8):
    """F fitted on every fitted area's inliers and the whole-image matches together: the
    geometry most matches agree on, against which each area is judged ("consensus").
    None when it has fewer than ``min_inliers`` inliers (or 8)."""
    pooled = _concat(list(inliers) + [global_matches])
    if len(pooled) < 8:
        return None
    F, mask = estimate_fundamental(pooled.points0, pooled.points1, threshold_px=thr)
    return F if F is not None and mask.sum() >= max(8, min_inliers) else None


def call_once(global_matches: GlobalMatches) -> GlobalMatches:
    """A callable giving the global matches, called at most once; values pass through."""
    if not callable(global_matches):
        return global_matches
    memo: list = []

    def get():
        if not memo:
            memo.append(global_matches())
        return memo[0]
    return get


def _check_shape(shape, field: str) -> tuple[int, int]:
    try:
        h, w = int(shape[0]), int(shape[1])
    except (TypeError, ValueError, IndexError):
        raise InputError(f"{field} must be (height, width, ...), got {shape!r}", field=field) from None
    if h < 1 or w < 1:
        raise InputError(f"{field} must be positive, got {shape!r}", field=field)
    return h, w


def match_thresholds(conf: Mapping[str, Any], global_matches: GlobalMatches,
                     n_pairs: int) -> tuple[int, int]:
    """``(min_matches, min_inliers)`` of step 1.  ``"auto"`` scales them with the point
    matcher's density: :data:`AUTO_SHARE` of the whole-image match count, within
    [:data:`AUTO_FLOOR`, 100] (min_inliers: two thirds of that).  100 is SPEC 6's number,
    set for dense matchers; a sparse matcher with 600 whole-image matches has 30-200 in a
    right area pair (issue 11), so a fixed 100 threw most right pairs away."""
    mm, mi = conf["min_matches"], conf["min_inliers"]
    if "auto" in (mm, mi) and n_pairs:
        n = len(resolve_global(global_matches))
        auto = int(round(min(100.0, max(AUTO_FLOOR, AUTO_SHARE * n))))
        mm = auto if mm == "auto" else mm
        mi = max(8, (2 * auto) // 3) if mi == "auto" else mi
    return (100 if mm == "auto" else mm), (100 if mi == "auto" else mi)


#: "auto" thresholds: 5 % of the whole-image matches (xfeat_star's 2000-5000 give SPEC 6's
#: 100; xfeat_lighterglue's 300-900 on indoor pairs give 20-45), never under 20
AUTO_SHARE = 0.05
AUTO_FLOOR = 20


def geometric_area_matching(area_matches: Sequence[Matches | None], boxes: Sequence[tuple],
                            shape0, shape1, global_matches: GlobalMatches = None,
                            conf: Mapping[str, Any] | None = None,
                            windows: Sequence[tuple | None] | None = None) -> FusionResult:
    """GAM (SPEC 6) on per-area matches already in full-image pixels.

    ``area_matches[i]``: the matches of area pair i inside its boxes (None: invalid pair);
    ``boxes[i]``: ``(box0, box1)``; ``shape0``/``shape1``: the images' ``(H, W, ...)``;
    ``global_matches``: whole-image matches in full-image pixels or a callable giving them
    (called only for the collection or the fallback); ``windows[i]``: optional crop windows.
    """
    conf = make_conf(conf)
    (h0, w0), (h1, w1) = _check_shape(shape0, "shape0"), _check_shape(shape1, "shape1")
    if len(area_matches) != len(boxes):
        raise InputError(f"{len(area_matches)} match sets for {len(boxes)} area pairs",
                         field="area_matches")
    for i, m in enumerate(area_matches):
        if m is not None and not isinstance(m, Matches):
            raise InputError(f"area_matches[{i}] must be Matches or None, got {type(m).__name__}",
                             field="area_matches")
    boxes = parse_area_pairs(list(boxes))
    global_matches = call_once(global_matches)
    windows = list(windows) if windows is not None else [None] * len(boxes)
    thr = conf["f_threshold_px"]
    min_matches, min_inliers = match_thresholds(conf, global_matches, len(boxes))

    # step 1: F_i and its inliers per area pair with enough matches
    status, fits, n_inl = [], {}, [0] * len(boxes)  # fits[i] = (F_i, inlier matches, d_i)
    for i, m in enumerate(area_matches):
        if m is None:
            status.append("invalid_box")
        elif len(m) <= min_matches or len(m) < 8:
            status.append("few_matches")
        else:
            F, mask = estimate_fundamental(m.points0, m.points1, threshold_px=thr)
            n_inl[i] = 0 if F is None else int(mask.sum())
            if F is None or mask.sum() < 8:
                status.append("no_model")
            elif mask.sum() <= min_inliers:
                status.append("few_inliers")
            else:
                inl = m.select(mask)
                d = float(sampson_distance(F, inl.points0, inl.points1).mean())
                fits[i] = (F, inl, d)
                status.append("fitted")

    # steps 2-3: tau and the consistency of each fitted area
    tau, consistency, consensus = None, {}, None
    if fits:
        tau = conf["phi"] * float(np.mean([d for _, _, d in fits.values()]))
        inliers = [inl for _, inl, _ in fits.values()]
        if conf["consistency"] in ("consensus", "global"):
            g = resolve_global(global_matches)
            if conf["consistency"] == "global":
                # F_g is trusted as an area's F is: with more than min_inliers inliers; a
                # weaker one (a hard pair's few whole-image matches) gives way to the consensus
                consensus = _consensus([], g, thr, min_inliers + 1)
                if consensus is None:
                    consensus = _consensus(inliers, g, thr)
            else:
                consensus = _consensus(inliers, g, thr)
        for i, (F, inl, _) in fits.items():
            if consensus is not None:
                consistency[i] = float(np.median(sampson_distance(consensus, inl.points0,
                                                                  inl.points1)))
            elif conf["consistency"] == "mean":
                pooled = _concat(inliers)
                consistency[i] = float(sampson_distance(F, pooled.points0, pooled.points1).mean())
            else:
                per_area = [sampson_distance(F, m.points0, m.points1).mean() for m in inliers]
                consistency[i] = float(np.median(per_area))
            status[i] = "kept" if consistency[i] <= tau else "inconsistent"
    kept = [i for i, s in enumerate(status) if s == "kept"]

    records = tuple(
        AreaRecord(box0=tuple(float(v) for v in boxes[i][0]), box1=tuple(float(v) for v in boxes[i][1]),
                   n_matches=0 if area_matches[i] is None else len(area_matches[i]),
                   n_inliers=n_inl[i], kept=status[i] == "kept",
                   mean_sampson=fits[i][2] if i in fits else None,
                   consistency=consistency.get(i), status=status[i],
                   window0=(windows[i] or (None, None))[0], window1=(windows[i] or (None, None))[1])
        for i in range(len(boxes)))
    log.debug("GAM: %d pairs, %d fitted, %d kept, tau=%s", len(boxes), len(fits), len(kept), tau)

    # step 5: nothing kept -> the global matches
    if not kept:
        return FusionResult(resolve_global(global_matches), records, tau, True, False, 0, 0.0, 0.0)

    occ0 = occupancy([boxes[i][0] for i in kept], w0, h0)
    occ1 = occupancy([boxes[i][1] for i in kept], w1, h1)
    fused = _concat([fits[i][1] for i in kept])
    if consensus is not None and conf["screen_kept"]:
        # a kept area's own F_i inliers may still hold matches the whole-image geometry
        # rejects (a misplaced box whose wrong matches F_i fits); keep those within tau
        fused = fused.select(sampson_distance(consensus, fused.points0, fused.points1) <= tau)

    # step 4: global match collection when the kept areas cover little of either image
    collected, n_added, extra = False, 0, Matches.empty()
    if conf["collect"] == "all":  # every whole-image match; the pose estimator sorts them out
        extra = resolve_global(global_matches)
        collected, n_added = True, len(extra)
    elif occ0 <= conf["occupancy"] or occ1 <= conf["occupancy"]:
        if consensus is not None:  # the model every kept area agreed with
            F = consensus
            mask = sampson_distance(F, fused.points0, fused.points1) <= thr
        else:
            F, mask = estimate_fundamental(fused.points0, fused.points1, threshold_px=thr)
        g = resolve_global(global_matches) if F is not None else Matches.empty()
        if F is not None and len(g) and mask.any():
            inl = fused.select(mask)
            mean_sd = float(sampson_distance(F, inl.points0, inl.points1).mean())
            d = sampson_distance(F, g.points0, g.points1)
            extra = g.select(d <= conf["global_factor"] * mean_sd)
            collected, n_added = True, len(extra)
    out = dedupe_matches(_concat([fused, extra]), conf["dedup_px"])
    return FusionResult(out, records, tau, False, collected, n_added, occ0, occ1)
