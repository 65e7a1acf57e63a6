"""The Markdown results page (``docs/results.md``), written by ``a2pm results``."""

from __future__ import annotations

import datetime
import os
import platform
from collections import defaultdict
from pathlib import Path

import torch

from ..geometry import pose_auc
from .report import format_table, summary_table

__all__ = ["write_results_page", "render_results_page"]

#: the per-pair figure shown side by side for every matcher, by kind
_PAIR_KEY = {"pose": "err_pose", "rectified": "err_pose", "homography": None, "fundamental": "epi_px"}


def _per_pair_table(results: list[dict]) -> str:
    kind = results[0]["kind"]
    key = _PAIR_KEY[kind]
    headers = ["pair"] + [f"{r['area']}+{r['matcher']}@{r['size']}" for r in results]
    rows = []
    for i, p in enumerate(results[0]["pairs"]):
        k = key or ("transfer_px" if "transfer_px" in p else "corner_px")
        rows.append([p["id"]] + [r["pairs"][i].get(k) for r in results])
    what = {"err_pose": "pose error (deg, max of R and t)", "epi_px": "median epipolar distance (px)",
            None: "median transfer error / mean corner error (px)"}[key]
    return f"Per pair: {what}; `inf` = no model found.\n\n" + format_table(headers, rows, True)


def _by_source_table(results: list[dict]) -> str:
    sources = results[0]["summary"].get("by_source")
    if not sources:
        return ""
    headers = ["source", "matcher", "area", "size", "pairs", "AUC@5", "AUC@10", "AUC@20", "|dy|<1px %"]
    rows = [[s, r["matcher"], r["area"], r["size"], r["summary"]["by_source"][s]["n_pairs"],
             *(r["summary"]["by_source"][s].get(k) for k in ("auc5", "auc10", "auc20", "share_dy_lt1"))]
            for s in sources for r in results]
    return format_table(headers, rows, True)


#: the headline figure of each kind and whether higher is better
_HEADLINE = {"pose": ("auc10", "AUC@10", True), "rectified": ("auc10", "AUC@10", True),
             "homography": ("median_transfer_px", "median transfer px", False),
             "fundamental": ("median_epi_px", "median epi px", False)}


def _versus_plain_table(results: list[dict]) -> str:
    """Each area method against plain matching with the same matcher and size, every set."""
    def run_key(r):
        return Path(r["data"]).name, r["matcher"], r["size"], r.get("estimator", "opencv")
    plain = {run_key(r): r for r in results if r["area"] == "none"}
    rows = []
    for r in results:
        base = plain.get(run_key(r))
        if r["area"] == "none" or base is None:
            continue
        key, label, higher = _HEADLINE[r["kind"]]
        a, b = base["summary"].get(key), r["summary"].get(key)
        delta = None if a is None or b is None else b - a
        if delta is None:
            verdict = "n/a"
        elif delta == 0:
            verdict = "same"
        else:
            verdict = "better" if (delta > 0 if higher else delta < 0) else "worse"
        relative = None if delta is None or not a else 100.0 * delta / abs(a)
        rows.append([Path(r["data"]).name, r["matcher"], r["size"],
                     r["area"] + ("" if run_key(r)[3] == "opencv" else f" ({run_key(r)[3]})"), label, a, b, delta,
                     verdict, relative,
                     r["seconds_per_pair"] / base["seconds_per_pair"],
                     "screened" if "raw_precision" in r["summary"] else
                     "no areas ran" if r["area"] == "auto" else "before screen"])
    if not rows:
        return ""
    headers = ["set", "matcher", "size", "area", "figure", "plain", "A2PM", "change", "",
               "change %", "time x plain", "fusion"]
    tally = []
    for area in dict.fromkeys(row[3] for row in rows):
        verdicts = [row[8] for row in rows if row[3] == area]
        tally.append(f"`{area}`: {verdicts.count('better')} better, {verdicts.count('worse')} "
                     f"worse, {verdicts.count('same')} the same of {len(verdicts)}")
    return format_table(headers, rows, True) + "\n\n" + "; ".join(tally) + "."


def _routed_gain(auto: dict, none: dict | None) -> tuple:
    """AUC@10 of ``auto``'s answers on the pairs its rule sent to the areas, of plain's on the
    same pairs, and their difference (what the area route gained there; the pairs it kept
    plain are plain's answers); Nones where there is no such pair or no plain run."""
    routed = {p["id"]: p["err_pose"] for p in auto["pairs"] if p.get("area_used", "none") != "none"}
    if not routed or none is None:
        return None, None, None
    plain = {p["id"]: p["err_pose"] for p in none["pairs"] if p["id"] in routed}
    if len(plain) != len(routed):
        return None, None, None
    a, b = (100.0 * pose_auc(list(errs.values()), (10,))[0] for errs in (routed, plain))
    return a, b, a - b


def _auto_table(results: list[dict]) -> str:
    """Per ``area="auto"`` run: AUC@10 beside plain's and DMESA's (same matcher, size,
    estimator), the share of pairs on which the rule ran the area stage, and on those pairs
    auto's AUC@10 against plain's (:func:`_routed_gain`)."""
    def key(r):
        return Path(r["data"]).name, r["matcher"], r["size"], r.get("estimator", "opencv")
    by = {(key(r), r["area"]): r for r in results if r["kind"] == "pose"}
    rows = []
    for (k, area), r in by.items():
        if area != "auto":
            continue
        none, dmesa = by.get((k, "none")), by.get((k, "dmesa"))
        auc = [x and x["summary"].get("auc10") for x in (none, dmesa, r)]
        best = max((a for a in auc[:2] if a is not None), default=None)
        rows.append([*k[:3], *auc, None if best is None else auc[2] - best,
                     r["summary"].get("areas_share"), *_routed_gain(r, none)])
    if not rows:
        return ""
    headers = ["set", "matcher", "size", "none", "dmesa", "auto", "auto - best of both",
               "areas share", "areas' pairs: auto", "plain", "gain"]
    return format_table(headers, rows, True)


def _diagnostics_table(results: list[dict]) -> str:
    """Per area run: what each stage did, judged against the ground truth (a2pm.eval.area_truth)."""
    runs = [r for r in results if r["area"] != "none" and "fallback_share" in r["summary"]]
    if not runs:
        return ""
    headers = ["set", "matcher", "size", "area", "proposals/pair", "raw precision",
               "area precision", "kept precision", "fallback share", "matches/area", "GAM status"]
    rows = []
    for r in runs:
        s = r["summary"]
        status = ", ".join(f"{k} {v}" for k, v in s.get("gam_status", {}).items()) or "-"
        # a run from before the fusion's support screen: its area_precision is the raw one
        raw, screened = ((s.get("raw_precision"), s.get("area_precision")) if "raw_precision" in s
                         else (s.get("area_precision"), None))
        rows.append([Path(r["data"]).name, r["matcher"], r["size"], r["area"],
                     s.get("proposals_per_pair"), raw, screened,
                     s.get("kept_precision"),
                     s.get("fallback_share"), s.get("matches_per_area"), status])
    return format_table(headers, rows, True)


def _combinations_table(results: list[dict]) -> str:
    """AUC@10 of each (area, matcher, size, estimator) on every pose set, and the mean over
    the pose sets that every well-covered combination (run on all but at most one of the
    sets) was run on: the fair comparison; a combination missing one of those gets none.
    (At most one: the area methods' rows cover the five dev pose sets but not the rectified
    one; at most two let XFeat*'s four plain sets cut the mean down to three.)"""
    pose = [r for r in results if r["kind"] in ("pose", "rectified")]
    combos: dict[tuple, dict[str, float]] = defaultdict(dict)
    for r in pose:
        combos[(r["area"], r["matcher"], r["size"], r.get("estimator", "opencv"))][
            Path(r["data"]).name] = r["summary"].get("auc10")
    if len(combos) < 2:
        return ""
    sets = sorted({s for c in combos.values() for s in c})
    covered = [c for c in combos.values() if len(c) >= len(sets) - 1]
    common = [s for s in sets if all(s in c for c in covered)]
    rows = []
    for (area, matcher, size, est), by_set in combos.items():
        have = common and all(s in by_set and by_set[s] is not None for s in common)
        mean = sum(by_set[s] for s in common) / len(common) if have else None
        rows.append([area, matcher, size, est, *(by_set.get(s) for s in sets), mean,
                     len(by_set)])
    rows.sort(key=lambda row: float("inf") if row[-2] is None else -row[-2])
    headers = ["area", "matcher", "size", "estimator", *sets,
               f"mean ({', '.join(common) or 'no set in common'})", "sets run"]
    return format_table(headers, rows, True)


def render_results_page(results: list[dict], command: str, not_run: list[str] = ()) -> str:
    by_set: dict[str, list[dict]] = defaultdict(list)
    for r in results:
        by_set[Path(r["data"]).name].append(r)
    today = datetime.date.today().isoformat()
    lines = [
        "# Results", "",
        f"Generated on {today} by `{command}` on {platform.machine()} with "
        f"{os.cpu_count()} CPU cores, torch {torch.__version__}"
        f"{' (CUDA)' if torch.cuda.is_available() else ' (CPU)'}.", "",
        "Protocol (`../shared/data/README.md`): each image resized so that its longer side is "
        "`size` pixels, K scaled with it; essential matrix with MAGSAC++ (0.5 px / mean focal, "
        "confidence 0.99999, 10000 iterations) and `recoverPose`; pose error = max(R, t direction) "
        "in degrees; AUC of the error curve at 5/10/20 degrees. AUCs and shares are percent. "
        "Homographies (3 px) and fundamental matrices (1 px) with MAGSAC++ in the resized frame, "
        "judged in the original frame. `ms/pair` times the matching of decoded full-size images "
        "(resizing included, models warm, decoding and metrics excluded); for area methods the "
        "per-image products (segmentation, the dense descriptor maps of DMESA and MESA) are "
        "cached first, as in a service that has seen the images (they cost once per image, not per pair).", "",
    ]
    if not_run:
        lines += [f"Not run (no saved result): {', '.join(not_run)}.", ""]
    versus = _versus_plain_table(results)
    if versus:
        lines += ["## Area-to-point matching against plain matching", "",
                  "The same matcher at the same size, alone (`none`) and inside matched areas; "
                  "pose sets by AUC@10 (higher is better), homography and fundamental sets by "
                  "their median pixel error (lower is better); `change %` relative to plain; "
                  "`fusion`: `screened` for runs with the fusion's support screen and the weak-F "
                  "rule (issue 11), `before screen` for older runs of the fusion without them "
                  "(their matches may differ where a denied proposal or a weak whole-image F "
                  "was involved).  `time x plain` compares runs that may have been timed under "
                  "different loads; `a2pm bench match` times both in one process.", "",
                  versus, ""]
    combinations = _combinations_table(results)
    if combinations:
        from ..pipeline import Pipeline
        d = Pipeline.default_conf
        lines += ["## Which combination is best", "",
                  "AUC@10 of every area method + matcher on every pose set (`-`: not run), "
                  "best first by the mean over the sets that every combination run on all but at "
                  "most one of them shares (a combination missing one of those gets no mean). "
                  f"The pipeline's and the service's default is area `{d['area']}`, matcher "
                  f"`{d['matcher']}`, size {d['size']}, estimator `{d['estimator']}` "
                  "(`a2pm.pipeline.Pipeline.default_conf`; the README says why).", "",
                  combinations, ""]
    auto = _auto_table(results)
    if auto:
        lines += ["## `area=\"auto\"`: the areas only where the whole-image match is weak", "",
                  "AUC@10 of plain (`none`), DMESA and `auto` with the same matcher; `areas "
                  "share`: the pairs on which the rule (`a2pm/auto_area.py`, README \"Defaults\") "
                  "ran DMESA, the others answered with the whole-image match; `areas' pairs`: "
                  "on the pairs the rule sent to the areas, auto's AUC@10 and plain's, and the "
                  "gain of the area route there (the other pairs are plain's answers). Its time "
                  "against plain is `a2pm bench match --area auto`'s (both in one process; the "
                  "README gives it).", "", auto, ""]
    diagnostics = _diagnostics_table(results)
    if diagnostics:
        lines += ["## What each stage did", "",
                  "Per area run: area pairs per image pair that passed the fusion's support "
                  "screen; `raw precision`, the share of the area matcher's proposals whose "
                  "boxes show the same part of the scene (both boxes' grid points carried by "
                  "depth, a homography or the true epipolar lines into the other box, at least "
                  "half of them each way: `a2pm/eval/area_truth.py`); `area precision`, the "
                  "same over the proposals that passed the screen (`min_support`: whole-image "
                  "matches leaving one box must land in the other; `-`: a run made before the "
                  "screen); "
                  "`kept precision`, the same over the pairs GAM kept; `fallback share`, the "
                  "image pairs answered with the whole-image matches alone; `matches/area`, the "
                  "median match count of a point-matched area pair; GAM's verdicts, summed.",
                  "", diagnostics, ""]
    for data, rs in by_set.items():
        name = Path(data).name
        lines += [f"## {name} ({rs[0]['kind']}, {rs[0]['n_pairs']} pairs)", "",
                  summary_table(rs, markdown=True), ""]
        by_source = _by_source_table(rs)
        if by_source:
            lines += ["By source:", "", by_source, ""]
        lines += ["<details><summary>Per-pair errors</summary>", "", _per_pair_table(rs), "",
                  "</details>", ""]
    lines += [DOC_LINKS]
    return "\n".join(lines)


#: the page's last line: the docs it belongs with (the page is regenerated, so it writes it)
DOC_LINKS = ("[README](../README.md) (which defaults, and why) · [performance.md](performance.md) "
             "(how these figures are measured, and the speed record) · [sfm.md](sfm.md) · "
             "[deploy.md](deploy.md)")


def write_results_page(path: str | Path, results: list[dict], command: str,
                       not_run: list[str] = ()) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(render_results_page(results, command, not_run) + "\n")
    os.replace(tmp, path)
