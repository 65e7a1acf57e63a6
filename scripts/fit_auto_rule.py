"""Fit ``area="auto"``'s thresholds (a2pm/auto_area.py) on half of the dev pose sets' pairs.

Offline: for every pair, the plain run's evidence (``evidence`` of the per-pair records of
``a2pm eval --area none``) and the pose errors of the plain and the DMESA runs; a rule
"areas when n_inliers < a or inlier_ratio < b or coverage < c or mean_confidence < d or
rotation_deg > e" picks DMESA's error where it fires, plain's elsewhere.  The thresholds are
chosen on the even-indexed pairs of every set and reported on the odd ones and on all.  One
rule for every set.  ``--objective target`` (the default) ranks rules by issue 28's targets on
the fit half: first the worst (set, matcher) cell's shortfall against "auto >= the better of
plain and DMESA - 1 point" (0 when every cell meets it), then the mean AUC@10 over sets and
matchers, then the fewest pairs with areas; ``--objective mean`` by the mean alone.

    python scripts/fit_auto_rule.py --evidence /tmp/autofit --runs docs/runs [--rule JSON]

Figures come from a plain run with ``evidence`` (``--evidence``, then ``--runs``) or else
from the auto run of the set (``auto_reason``: the same figures, made before the rule);
the pose errors of plain and DMESA from ``--runs``.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from a2pm.geometry import pose_auc

SETS = ("indoor", "kitti00", "rgbd", "strecha", "temple")
MATCHERS = ("aliked_lightglue", "xfeat_lighterglue")
GRID = {"min_inliers": [0, 25, 50, 75, 100, 125, 150, 200, 250, 300, 400, 500],
        "min_inlier_ratio": [0.0, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8],
        "min_coverage": [0.0, 0.1, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6],
        "min_mean_confidence": [0.0, 0.2, 0.3, 0.4, 0.5, 0.6],
        "max_rotation_deg": [10, 15, 20, 25, 30, 35, 40, 50, 180]}
FIGURE = {"min_inliers": "n_inliers", "min_inlier_ratio": "inlier_ratio",
          "min_coverage": "coverage", "min_mean_confidence": "mean_confidence",
          "max_rotation_deg": "rotation_deg"}


def _figures(evidence: Path, runs: Path, s: str, m: str):
    """Per pair, the plain match's figures: a plain run's ``evidence`` (``--evidence`` first,
    then ``--runs``) or an auto run's ``auto_reason`` (the same figures, made before the rule)."""
    for path in (evidence / f"{s}__{m}__none__640.json", runs / f"{s}__{m}__none__640.json"):
        if path.is_file():
            rows = json.loads(path.read_text())["pairs"]
            if rows and "evidence" in rows[0]:
                return [r["id"] for r in rows], [r["evidence"] for r in rows], str(path)
    path = runs / f"{s}__{m}__auto__640.json"
    if path.is_file():
        rows = json.loads(path.read_text())["pairs"]
        return [r["id"] for r in rows], [r["auto_reason"]["figures"] for r in rows], str(path)
    return None


def load(evidence: Path, runs: Path) -> dict:
    """(set, matcher) -> arrays: figures per threshold key, err_none, err_dmesa."""
    out = {}
    for s, m in itertools.product(SETS, MATCHERS):
        plain, dm = runs / f"{s}__{m}__none__640.json", runs / f"{s}__{m}__dmesa__640.json"
        figs = _figures(evidence, runs, s, m)
        if figs is None or not plain.is_file() or not dm.is_file():
            print(f"missing {s} {m}")
            continue
        ids, figures, source = figs
        plain, dmesa = json.loads(plain.read_text())["pairs"], json.loads(dm.read_text())["pairs"]
        assert ids == [p["id"] for p in plain] == [p["id"] for p in dmesa], (s, m)
        err = lambda rows: np.array([np.inf if r["err_pose"] is None else r["err_pose"]
                                     for r in rows])
        out[s, m] = {"figures": {k: np.array([np.nan if f.get(name) is None else f[name]
                                           for f in figures], dtype=float)
                                 for k, name in FIGURE.items()},
                     "none": err(plain), "dmesa": err(dmesa), "source": source}
    return out


def fires(data: dict, rule: dict) -> np.ndarray:
    """Areas: a figure under its ``min_`` threshold or over its ``max_`` one (an unknown
    figure, NaN, asks for nothing); as a2pm.auto_area.decide, the coverage only where the
    rotation is not looked at (unknown, or ``max_rotation_deg`` 180)."""
    f = data["figures"]
    by_rotation = np.isfinite(f["max_rotation_deg"]) & (rule.get("max_rotation_deg", 180) < 180)
    out = [f[k] > v if k.startswith("max_") else f[k] < v
           for k, v in rule.items() if k != "min_coverage"]
    if "min_coverage" in rule:
        out.append(~by_rotation & (f["min_coverage"] < rule["min_coverage"]))
    return np.any(out, axis=0)


def auc10(errors) -> float:
    return 100.0 * pose_auc(errors, (10,))[0] if len(errors) else float("nan")


def score(table: dict, rule: dict, half) -> tuple[float, float, dict]:
    """Mean AUC@10 of auto over (set, matcher), share of pairs with areas, per-combo rows."""
    rows, ran = {}, []
    for key, d in table.items():
        idx = np.arange(len(d["none"]))
        idx = idx if half is None else idx[idx % 2 == half]
        f = fires(d, rule)[idx]
        auto = np.where(f, d["dmesa"][idx], d["none"][idx])
        rows[key] = (auc10(d["none"][idx]), auc10(d["dmesa"][idx]), auc10(auto), float(f.mean()))
        ran.extend(f)
    return float(np.mean([r[2] for r in rows.values()])), float(np.mean(ran)), rows


def shortfall(rows: dict) -> float:
    """The worst cell's distance below "auto >= max(none, dmesa) - 1" (0: all meet it)."""
    return min(0.0, min(a - (max(n, d) - 1.0) for n, d, a, _ in rows.values()))


def fit(table: dict, keys, objective: str = "target") -> dict:
    best = None
    for values in itertools.product(*(GRID[k] for k in keys)):
        rule = dict(zip(keys, values))
        mean, share, rows = score(table, rule, 0)
        cand = (round(mean, 6), -share) if objective == "mean" else \
            (round(shortfall(rows), 6), round(mean, 6), -share)
        if best is None or cand > best[0]:
            best = (cand, rule)
    return best[1]


def report(table: dict, rule: dict, label: str) -> None:
    print(f"\n### {label}: {rule}")
    print("| half | set | matcher | none | dmesa | auto | areas share |\n|---|---|---|---|---|---|---|")
    for half, name in ((0, "fit (even)"), (1, "held out (odd)"), (None, "all")):
        mean, share, rows = score(table, rule, half)
        for (s, m), (n, d, a, sh) in rows.items():
            print(f"| {name} | {s} | {m} | {n:.1f} | {d:.1f} | {a:.1f} | {sh:.2f} |")
        for m in MATCHERS:
            sel = [v for (s, mm), v in rows.items() if mm == m]
            print(f"| {name} | mean | {m} | {np.mean([v[0] for v in sel]):.1f} | "
                  f"{np.mean([v[1] for v in sel]):.1f} | {np.mean([v[2] for v in sel]):.1f} | "
                  f"{np.mean([v[3] for v in sel]):.2f} |")


def real_runs(table: dict, runs: Path) -> None:
    """The real ``a2pm eval --area auto`` runs against plain and DMESA: AUC@10 per half, the
    targets (auto >= the better of both - 1 point per set; the mean above both)."""
    print("\n### real auto runs (docs/runs/*__auto__640.json)")
    print("| half | set | matcher | none | dmesa | auto | auto - max | areas share |\n"
          "|---|---|---|---|---|---|---|---|")
    for half, name in ((0, "fit (even)"), (1, "held out (odd)"), (None, "all")):
        means: dict[str, list] = {m: [] for m in MATCHERS}
        for (s, m), d in table.items():
            path = runs / f"{s}__{m}__auto__640.json"
            if not path.is_file():
                continue
            rows = json.loads(path.read_text())["pairs"]
            idx = np.arange(len(rows))
            idx = idx if half is None else idx[idx % 2 == half]
            auto = np.array([np.inf if rows[i]["err_pose"] is None else rows[i]["err_pose"]
                             for i in idx])
            ran = np.mean([rows[i]["area_used"] != "none" for i in idx])
            n, dm, a = auc10(d["none"][idx]), auc10(d["dmesa"][idx]), auc10(auto)
            means[m].append((n, dm, a, ran))
            print(f"| {name} | {s} | {m} | {n:.1f} | {dm:.1f} | {a:.1f} | {a - max(n, dm):+.1f} "
                  f"| {ran:.2f} |")
        for m, v in means.items():
            if v:
                n, dm, a, ran = np.mean(v, axis=0)
                print(f"| {name} | mean of {len(v)} | {m} | {n:.1f} | {dm:.1f} | {a:.1f} | "
                      f"{a - max(n, dm):+.1f} | {ran:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evidence", required=True, help="folder of the plain runs with evidence")
    ap.add_argument("--runs", default="docs/runs", help="folder of the DMESA runs")
    ap.add_argument("--rule", help="also report this rule (JSON: threshold key -> value)")
    ap.add_argument("--objective", choices=("target", "mean"), default="target",
                    help="how rules are ranked on the fit half (module docstring)")
    args = ap.parse_args()
    table = load(Path(args.evidence), Path(args.runs))
    print(f"{len(table)} (set, matcher) combinations; figures from")
    for key, d in table.items():
        print(f"  {key}: {d['source']}")
    for keys in (["min_inliers"], ["min_inlier_ratio"], ["min_coverage"],
                 ["min_mean_confidence"], ["min_inliers", "min_inlier_ratio"],
                 ["min_inliers", "min_coverage"], ["min_inlier_ratio", "min_coverage"],
                 ["min_inliers", "min_inlier_ratio", "min_coverage"], ["max_rotation_deg"],
                 ["min_inlier_ratio", "max_rotation_deg"],
                 ["min_inlier_ratio", "min_coverage", "max_rotation_deg"],
                 ["min_inliers", "min_inlier_ratio", "min_coverage", "max_rotation_deg"]):
        rule = fit(table, keys, args.objective)
        fit_mean, share, rows = score(table, rule, 0)
        held, hshare, hrows = score(table, rule, 1)
        print(f"{'+'.join(keys):60s} {rule}  fit {fit_mean:.2f} ({share:.2f} areas, worst "
              f"{shortfall(rows):+.2f})  held out {held:.2f} ({hshare:.2f}, worst "
              f"{shortfall(hrows):+.2f})")
    keys = ["min_inliers", "min_inlier_ratio", "min_coverage", "max_rotation_deg"]
    report(table, fit(table, keys, args.objective), "fit now: " + "+".join(keys))
    if args.rule:
        report(table, json.loads(args.rule), "the given rule")
    real_runs(table, Path(args.runs))


if __name__ == "__main__":
    main()
