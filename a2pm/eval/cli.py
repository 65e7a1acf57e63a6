"""``a2pm eval`` (one matcher on one set or a folder of sets) and ``a2pm results``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..atomic import write_json_atomic
from ..auto_area import make_auto_conf, parse_auto_conf
from ..errors import ConfigError
from ..geometry import ESTIMATORS
from ..point_matchers import available_matchers, get_matcher
from .datasets import find_sets
from .report import pairs_table, summary_table
from .results_page import write_results_page
from .runner import AREA_METHODS, check_eval_args, evaluate_set

__all__ = ["register", "write_json_atomic"]


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {value}")
    return value


def json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"must be a JSON object: {exc.msg}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("must be a JSON object, e.g. '{\"key\": 1}'")
    return value


def _matcher_conf(args) -> dict:
    return {"max_keypoints": args.max_keypoints} if args.max_keypoints else {}


def cmd_eval(args) -> int:
    check_eval_args(args.area, args.size, args.estimator, args.estimator_threshold)
    auto_conf = parse_auto_conf(args.auto_conf)
    if auto_conf is not None and args.area != "auto":
        raise ConfigError("--auto-conf is for --area auto", field="auto_conf")
    sets = find_sets(args.data)          # validates every manifest before any work
    if args.json:
        out = Path(args.json)
        if out.is_dir():
            raise ConfigError(f"--json {out} is a folder; give a file path", field="json")
    matcher = get_matcher(args.matcher, _matcher_conf(args), device=args.device)
    pipeline = _pipeline(args) if args.area != "none" else None
    if pipeline is not None:  # bad area settings refused before any work
        area = make_auto_conf(auto_conf)["area"] if args.area == "auto" else args.area
        pipeline.area_matcher(area, args.area_conf)
    results = [evaluate_set(s, matcher, size=args.size, area=args.area,
                            progress=not args.no_progress, pipeline=pipeline,
                            estimator=args.estimator, estimator_threshold=args.estimator_threshold,
                            auto_conf=auto_conf, area_conf=args.area_conf,
                            segmenter_conf=_segmenter_conf(args), fusion_conf=args.fusion_conf)
               for s in sets]
    md = args.markdown
    for r in results:
        print(f"\n{'## ' if md else ''}{Path(r['data']).name} ({r['kind']}, {r['n_pairs']} pairs)\n")
        print(summary_table([r], markdown=md))
        print()
        print(pairs_table(r, markdown=md))
    if args.json:
        write_json_atomic(args.json, results[0] if len(results) == 1 else results)
    return 0


def _segmenter_conf(args) -> dict | None:
    """--segmenter-conf's JSON object with --segmenter-preset's name in it (None: neither)."""
    conf = {}
    if args.segmenter_conf:
        try:
            conf = json.loads(args.segmenter_conf)
        except ValueError as exc:
            raise ConfigError(f"--segmenter-conf is not JSON ({exc})", field="segmenter_conf") \
                from None
        if not isinstance(conf, dict):
            raise ConfigError("--segmenter-conf must be a JSON object of settings, e.g. "
                              '\'{"points_per_side": 12}\'', field="segmenter_conf")
    if args.segmenter_preset:
        conf["preset"] = args.segmenter_preset
    return conf or None


def _pipeline(args):
    """One pipeline (and one cache: segmentations survive between runs) for all area runs."""
    from ..cache import Cache
    from ..pipeline import Pipeline
    cache = Cache.disabled() if args.no_cache else Cache(args.cache_dir)
    return Pipeline(device=args.device, cache=cache)


def cmd_results(args) -> int:
    sizes = args.size or [640]
    areas = args.area or ["none"]
    for size in sizes:
        for area in areas:
            check_eval_args(area, size, args.estimator, args.estimator_threshold)
    if args.saved_only and not args.runs_dir:
        raise ConfigError("--saved-only needs --runs-dir", field="saved_only")
    matchers = args.matchers or available_matchers()
    sets = find_sets(args.data)
    built = [get_matcher(m, device=args.device) for m in matchers]
    pipeline = _pipeline(args) if areas != ["none"] else None
    def run(s, m, size, area):
        suffix = "" if args.estimator == "opencv" and args.estimator_threshold is None else \
            f"__{args.estimator}" + ("" if args.estimator_threshold is None
                                     else f"{args.estimator_threshold:g}")
        saved = Path(args.runs_dir) / f"{s.name}__{m.name}__{area}__{size}{suffix}.json" \
            if args.runs_dir else None
        if saved is not None and saved.is_file():  # a finished run of an earlier invocation
            return json.loads(saved.read_text())
        if args.saved_only:
            skipped.append(f"{s.name} {area}+{m.name}@{size}")
            return None
        result = evaluate_set(s, m, size=size, area=area, progress=not args.no_progress,
                              pipeline=pipeline, estimator=args.estimator,
                              estimator_threshold=args.estimator_threshold)
        if saved is not None:
            write_json_atomic(saved, result)
        return result

    skipped: list[str] = []
    results = [r for r in (run(s, m, size, area) for s in sets for m in built for size in sizes
                           for area in areas) if r is not None]
    write_results_page(args.out, results, command=" ".join(["a2pm", *sys.argv[1:]]),
                       not_run=skipped)
    print(f"wrote {args.out} ({len(results)} runs" + (f", {len(skipped)} not run" if skipped else "")
          + ")")
    return 0


def register(commands, bench) -> None:
    p = commands.add_parser("eval", help="evaluate a point matcher on sets with ground truth")
    p.add_argument("--data", required=True, help="a set folder (with pairs.jsonl) or a folder of sets")
    p.add_argument("--matcher", required=True, choices=available_matchers())
    p.add_argument("--area", default="none", choices=AREA_METHODS,
                   help="area method; auto: the areas only where the whole-image match is weak")
    p.add_argument("--auto-conf", metavar="JSON", default=None,
                   help="with --area auto: the rule's settings (a2pm/auto_area.py)")
    p.add_argument("--size", type=positive_int, default=640,
                   help="longer image side in pixels for the point matcher (default 640)")
    p.add_argument("--max-keypoints", type=positive_int, default=None,
                   help="override the matcher's keypoint budget")
    p.add_argument("--area-conf", type=json_object, default=None, metavar="JSON",
                   help='the area matcher\'s settings, e.g. \'{"patch_features": "aliked"}\'')
    p.add_argument("--fusion-conf", type=json_object, default=None, metavar="JSON",
                   help='the fusion\'s settings (a2pm/fusion/_conf.py), e.g. '
                        '\'{"crop_features": "extract"}\'')
    p.add_argument("--device", default="auto", help="auto (GPU when present), cpu or cuda[:N]")
    _estimator_args(p)
    _segmenter_args(p)
    p.add_argument("--json", metavar="OUT", help="write the result document here (strict JSON)")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _cache_args(p)
    p.set_defaults(func=cmd_eval)

    r = commands.add_parser("results", help="regenerate the results page (every matcher, every set)")
    r.add_argument("--data", required=True)
    r.add_argument("--out", default="docs/results.md")
    r.add_argument("--matchers", nargs="+", choices=available_matchers())
    r.add_argument("--size", type=positive_int, nargs="+", help="sizes (default 640)")
    r.add_argument("--area", nargs="+", choices=AREA_METHODS, help="area methods (default none)")
    r.add_argument("--device", default="auto")
    _estimator_args(r)
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--runs-dir", metavar="DIR",
                   help="keep each run's JSON here; a run whose JSON is already there is not redone "
                        "(delete the folder to start over)")
    r.add_argument("--saved-only", action="store_true",
                   help="with --runs-dir: render only the runs saved there, list the others as not run")
    _cache_args(r)
    r.set_defaults(func=cmd_results)


def _estimator_args(p) -> None:
    p.add_argument("--estimator", default="opencv", choices=ESTIMATORS,
                   help="robust estimator of E / F / H: opencv (MAGSAC++, default) or poselib "
                        "(LO-RANSAC)")
    p.add_argument("--estimator-threshold", type=positive_float, default=None, metavar="PX",
                   help="its inlier threshold in pixels at --size (default: the estimator's own, "
                        "0.5 px for opencv's E, 1 px for poselib's)")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {value}")
    return value


def _segmenter_args(p) -> None:
    p.add_argument("--segmenter-preset", metavar="NAME",
                   help="area methods: the segmenter's preset (mobilesam: fast, balanced, quality; "
                        "default: fast on the CPU, quality on a GPU)")
    p.add_argument("--segmenter-conf", metavar="JSON",
                   help="area methods: segmenter settings over the preset, a JSON object, e.g. "
                        '\'{"points_per_side": 12}\'')


def _cache_args(p) -> None:
    p.add_argument("--cache-dir", default=None,
                   help="segmentation / feature cache (default: $A2PM_CACHE_DIR or ~/.cache/a2pm)")
    p.add_argument("--no-cache", action="store_true", help="keep nothing between runs")
