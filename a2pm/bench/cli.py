"""``a2pm bench match``, ``segment``, ``pairs``, ``localize``, ``retrieval`` and ``sfm``: the
library's benchmarks on the command line (registered through a2pm.cli.COMMAND_MODULES).

The benchmarks themselves (:mod:`.match`, :mod:`.segment`, :mod:`.pairs`, :mod:`.sfm`) are
imported only when their command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import InputError

__all__ = ["register"]


def register(commands, bench) -> None:
    _register_match(bench)
    _register_segment(bench)
    _register_pairs(bench)
    _register_localize(bench)
    _register_sfm(bench)


# ------------------------------------------------------------------ a2pm bench match

def cmd_bench_match(args) -> int:
    from ..atomic import write_json_atomic
    from ..eval.report import format_table
    from .match import bench_match
    out = bench_match(args.data, args.matcher, args.area, args.size, args.limit, args.device,
                      max_areas=args.max_areas, mesa_similarity=args.mesa_similarity,
                      cold=args.cold,
                      crop_keypoints=getattr(args, "crop_keypoints", "default"),
                      crop_features=args.crop_features)
    print(f"{out['n_pairs']} pairs, {out['matcher']} at {out['size']}, area {out['area']}; "
          f"decoding both files {1000 * out['decode_seconds_per_pair']:.0f} ms a pair")
    route = f"{out['area']} + {out['matcher']}"
    cold = "cold_seconds_per_pair" in out
    head = ["method", "seen ms/pair", "x plain", "again ms/pair"] + (
        ["never seen ms/pair", "x plain"] if cold else [])

    def row(label, seen, ratio, again, cold_s=None, cold_ratio=None):
        return [label, 1000 * seen, ratio, 1000 * again] + (
            [1000 * cold_s, cold_ratio] if cold else [])
    rows = [["matcher call " + out["matcher"] + " (no cache)", 1000 * out["matcher_seconds_per_pair"],
             out["matcher_seconds_per_pair"] / out["plain_seconds_per_pair"], None]
            + ([None, None] if cold else []),
            row("plain " + out["matcher"] + " (pipeline, area none)",
                out["plain_seconds_per_pair"], 1.0, out["repeat_plain_seconds_per_pair"],
                out.get("cold_plain_seconds_per_pair"), 1.0)]
    for mode, r in out["routes"].items():
        rows.append(row(f"{route}, crops {mode}", r["seconds_per_pair"], r["ratio"],
                        r["repeat_seconds_per_pair"], r.get("cold_seconds_per_pair"),
                        r.get("cold_ratio")))
    if "whole_budget_seconds_per_pair" in out:
        rows.append([f"{route}, crops with the whole keypoint budget",
                     1000 * out["whole_budget_seconds_per_pair"], out["whole_budget_ratio"],
                     None] + ([None, None] if cold else []))
    print(format_table(head, rows))
    print()
    stage_rows = []
    names = [("plain", out["plain_stages"], out.get("cold_plain_stages", {}))]
    names += [(mode, r["stages"], r.get("cold_stages", {})) for mode, r in out["routes"].items()]
    for stage in dict.fromkeys(k for _, seen, c in names for k in (*seen, *c)):
        stage_rows.append([stage] + [1000 * d.get(stage, 0.0) for _, seen, c in names
                                     for d in ((seen, c) if cold else (seen,))])
    print(format_table(["stage ms/pair"] + [f"{n} {w}" for n, _, _ in names
                                            for w in (("seen", "never") if cold else ("seen",))],
                       stage_rows))
    print(f"\narea pairs found {out['area_pairs_found_per_pair']:.1f}, point-matched "
          f"{out['area_pairs_matched_per_pair']:.1f} per pair (max_areas {out['max_areas']}); "
          f"the same pair again: {out['repeat_ratio']:.2f}x its seen time")
    print(f"cache {out['cache_bytes_per_image'] / 2 ** 20:.2f} MiB an image (its own products); "
          f"peak RSS {out['max_rss_bytes'] / 2 ** 30:.2f} GiB")
    if cold:
        print(f"never seen: A2PM / plain = {out['cold_ratio']:.2f}; seen / never seen = "
              f"{out['seen_over_cold']:.2f}")
    if out["area"] == "auto":
        print(f"area auto: the areas ran on {100 * out['areas_share']:.0f} % of the pairs")
    if "mesa_over_dmesa" in out:
        print()
        print(format_table(["area matching alone (warm)", "ms/pair", "x dmesa"], [
            ["dmesa", 1000 * out["dmesa_area_seconds_per_pair"], 1.0],
            ["mesa", 1000 * out["mesa_area_seconds_per_pair"], out["mesa_over_dmesa"]],
            ["mesa without pruning", 1000 * out["mesa_unpruned_area_seconds_per_pair"],
             out["mesa_unpruned_area_seconds_per_pair"] / out["dmesa_area_seconds_per_pair"]]]))
        print(f"\nMESA / DMESA = {out['mesa_over_dmesa']:.2f} (target <= 3; paper 4.7); "
              f"similarity evaluations per pair {out['similarity_evaluations']:.0f} with pruning, "
              f"{out['similarity_evaluations_unpruned']:.0f} without "
              f"({out['similarity_pruned']:.0f} answered by pruning); "
              f"MESA areas per pair {out['mesa_areas_per_pair']:.1f}")
    if args.json:
        write_json_atomic(args.json, out)
    return 0


def _count_or_none(text: str):
    if text.lower() == "none":
        return None
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of keypoints >= 1 or 'none', "
                                         f"got {text!r}")
    return int(text)


def _register_match(bench) -> None:
    from ..area_matchers.mesa import SIMILARITIES
    from ..eval.cli import positive_int
    from ..eval.runner import AREA_METHODS
    from ..fusion._conf import default_conf as fusion_defaults
    from ..point_matchers import available_matchers
    p = bench.add_parser("match", help="time plain matching against the A2PM pipeline (warm)")
    p.add_argument("--data", required=True)
    p.add_argument("--matcher", default="xfeat_star", choices=available_matchers())
    p.add_argument("--area", default="dmesa", choices=[a for a in AREA_METHODS if a != "none"])
    p.add_argument("--size", type=positive_int, default=640)
    p.add_argument("--limit", type=positive_int, default=None, help="first N pairs only")
    p.add_argument("--device", default="auto")
    p.add_argument("--crop-keypoints", type=_count_or_none, default=argparse.SUPPRESS,
                   metavar="N",
                   help="keypoints of a full-size area crop of a LightGlue matcher, or 'none' for "
                        f"its whole budget (default: the fusion's, {fusion_defaults['crop_keypoints']})")
    p.add_argument("--max-areas", type=positive_int, default=None,
                   help="area pairs point-matched per image pair (default: the fusion's, 2)")
    p.add_argument("--mesa-similarity", choices=SIMILARITIES, default=None,
                   help="with --area mesa: MESA's area similarity (default: image)")
    p.add_argument("--cold", action="store_true",
                   help="also time each pair never seen (cache emptied first): cold_seconds_per_pair")
    p.add_argument("--crop-features", choices=["extract", "shared", "both"], default=None,
                   help="area crops extracted anew or taken from the images' shared features; "
                        "both: each timed in the same loops (default: the matcher's own)")
    p.add_argument("--json", metavar="OUT")
    p.set_defaults(func=cmd_bench_match)


# ---------------------------------------------------------------- a2pm bench segment

def _register_segment(bench) -> None:
    from ..segmentation.cli import _setting
    p = bench.add_parser("segment", help="segmentation speed and box recall against the stock "
                                         "MobileSAM mask generator")
    p.add_argument("--data", required=True, help="data folder (pairs.jsonl, or a folder of images)")
    p.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N images")
    p.add_argument("--reference-cache", metavar="PATH",
                   help="JSON file keeping the stock generator's boxes and timings between runs")
    p.add_argument("--no-table", action="store_true", help="skip the table of other settings")
    p.add_argument("--set", dest="settings", action="append", type=_setting, default=[],
                   metavar="KEY=VALUE", help="change a setting of ours (repeatable)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    p.set_defaults(func=_bench_segment)


def _bench_segment(args) -> int:
    from .segment import format_report, run_segment_bench

    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    report = run_segment_bench(args.data, limit=args.limit, reference_cache=args.reference_cache,
                               table=not args.no_table, device=args.device,
                               conf=dict(args.settings) or None, progress=progress)
    print(format_report(report))
    if args.json:
        from ..atomic import write_json_atomic
        write_json_atomic(args.json, report, indent=2)
    return 0


# ------------------------------------------------------------------ a2pm bench pairs

def _register_pairs(bench) -> None:
    from ..sfm.run import default_conf
    p = bench.add_parser("pairs", help="pairs/s of exhaustive matching with and without "
                                       "the per-image feature cache")
    p.add_argument("--images", required=True, metavar="DIR")
    p.add_argument("--matcher", help=f"default {default_conf['matcher']} (a2pm sfm's)")
    p.add_argument("--area", default="none")
    p.add_argument("--size", type=int, help=f"default {default_conf['size']}")
    p.add_argument("--max-keypoints", type=int, help="default a2pm sfm's")
    p.add_argument("--limit", type=int, help="the first N images only")
    p.add_argument("--device", default="auto")
    p.add_argument("--json", help="also write the result here")
    p.set_defaults(func=_bench_pairs)


def _bench_pairs(args) -> int:
    from .pairs import bench_pairs
    out = bench_pairs(args.images, matcher=args.matcher, area=args.area, size=args.size,
                      max_keypoints=args.max_keypoints, limit=args.limit, device=args.device)
    text = json.dumps(out, indent=1)
    if args.json:
        from ..atomic import write_text_atomic
        write_text_atomic(Path(args.json), text + "\n")
    print(text)
    return 0


# ------------------------------------------------------------------ a2pm bench localize, retrieval

def _bench_localize(args) -> int:
    from ..localize.cli import loc_conf, pipeline, write_json
    from .localize import bench_localize
    if args.extend:
        if args.map or args.queries:
            raise InputError("--extend builds its own maps and queries: give no --map or "
                             "--queries with it", field="extend")
        from .extend import bench_extend
        write_json(args.json, bench_extend(args.extend, work=args.work, device=args.device,
                                           conf={"localize": loc_conf(args)},
                                           progress=not args.no_progress))
        return 0
    if not args.map or not args.queries:
        raise InputError("--map and --queries are required (or --extend SET)", field="map")
    sweep = None
    if args.sweep_json:
        floats = lambda text: [float(v) for v in text.split(",") if v]  # noqa: E731
        sweep = {"json": args.sweep_json, "ks": [int(v) for v in floats(args.ks)],
                 "radii": floats(args.radii), "max_errors": floats(args.max_errors)}
    out = bench_localize(args.map, args.queries, args.cameras, conf=loc_conf(args),
                         subset=args.subset, arbitrary_scale=args.arbitrary_scale,
                         pipeline=pipeline(args), details=args.details, sweep=sweep,
                         progress=not args.no_progress, match_calls=args.match_calls)
    write_json(args.json, out)
    return 0


def _bench_retrieval(args) -> int:
    from ..localize.cli import write_json
    from .localize import bench_retrieval
    sizes = [int(s) for s in args.sizes.split(",") if s]
    write_json(args.json, bench_retrieval(sizes, dim=args.dim, k=args.k))
    return 0


def _bench_alignment(args) -> int:
    from ..localize.cli import write_json
    from .alignment import bench_alignment
    write_json(args.json, bench_alignment(args.map, args.cameras, args.details))
    return 0


def _register_localize(bench) -> None:
    from ..localize.cli import localize_flags
    p = bench.add_parser("localize", help="localization accuracy against ground truth")
    localize_flags(p, required=False)
    p.add_argument("--extend", action="append", metavar="SET",
                   help="instead of --map and --queries: a set folder (images/, cameras.jsonl; "
                        "repeatable): a map of its first third extended with its second "
                        "against one built from both, localizing its last third "
                        "(a2pm.bench.extend)")
    p.add_argument("--work", metavar="DIR", help="with --extend: keep the maps here")
    p.add_argument("--arbitrary-scale", action="store_true",
                   help="the truth's unit is arbitrary: positions as a share of the largest "
                        "distance between two database cameras")
    p.add_argument("--json", metavar="OUT")
    p.add_argument("--match-calls", action="store_true",
                   help="also time each query warm against one match call per database image "
                        "it matched (seconds_per_query_warm, match_calls_seconds, "
                        "ratio_to_matches)")
    p.add_argument("--sweep-json", metavar="OUT",
                   help="also redo the 2D-3D step and the pose with the same matches for "
                        "every --ks x --radii x --max-errors, and write the figures here")
    p.add_argument("--ks", default="1,2,3,5", metavar="K,K,...")
    p.add_argument("--radii", default="0.5,1,2,4,8", metavar="PX,PX,...")
    p.add_argument("--max-errors", default="4,8,12,16", metavar="PX,PX,...")
    p.set_defaults(func=_bench_localize)

    p = bench.add_parser("alignment", help="where a localization bench's errors come from: "
                         "the map's database cameras and the alignment's rotation")
    p.add_argument("--map", required=True, help="the map folder")
    p.add_argument("--cameras", required=True, metavar="cameras.jsonl", help="the truth")
    p.add_argument("--details", required=True, metavar="rows.jsonl",
                   help="a2pm bench localize --details on that map")
    p.add_argument("--json", metavar="OUT")
    p.set_defaults(func=_bench_alignment)

    p = bench.add_parser("retrieval", help="retrieval time against synthetic index sizes")
    p.add_argument("--sizes", default="1000,10000,100000")
    p.add_argument("--dim", type=int, default=1024)
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--json", metavar="OUT")
    p.set_defaults(func=_bench_retrieval)


# ------------------------------------------------------------------ a2pm bench sfm

def _register_sfm(bench) -> None:
    from ..eval.cli import positive_int
    from ..sfm.run import default_conf, presets
    p = bench.add_parser("sfm", help="a2pm's SfM against COLMAP's SIFT pipeline (same pairs, "
                                     "same mapper) on sets with ground truth")
    p.add_argument("--data", required=True, nargs="+", metavar="DIR",
                   help="set folders, each with images/ and cameras.jsonl (K, R, t)")
    from ..sfm.cli import pair_source_flags
    pair_source_flags(p)
    p.add_argument("--preset", default="default", choices=list(presets),
                   help="a2pm's named settings (a2pm.sfm.presets)")
    p.add_argument("--matcher", help=f"point matcher (default {default_conf['matcher']})")
    p.add_argument("--area", help=f"area method (default {default_conf['area']})")
    p.add_argument("--size", type=positive_int,
                   help=f"a2pm's matching size, longer side (default {default_conf['size']})")
    p.add_argument("--max-keypoints", type=positive_int, metavar="N",
                   help="the point matcher's keypoints per image")
    p.add_argument("--work", metavar="DIR",
                   help="keep the run folders here (default: a temporary folder, removed)")
    p.add_argument("--json", metavar="OUT", help="also write the result here")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.set_defaults(func=_bench_sfm)


def _bench_sfm(args) -> int:
    from ..atomic import write_json_atomic
    from ..eval.report import format_table
    from ..sfm.run import resolve_conf
    from .sfm import bench_sfm

    conf = resolve_conf(args.preset, matcher=args.matcher, area=args.area, size=args.size)
    if args.max_keypoints is not None:
        conf = resolve_conf(conf, matcher_conf={**conf["matcher_conf"],
                                                "max_keypoints": args.max_keypoints})
    pair_kw = {"exhaustive": args.exhaustive, "sequential": args.sequential,
               "pairs": args.pairs, "retrieval": args.retrieval}
    out = bench_sfm(args.data, conf=conf, pair_kw=pair_kw, work=args.work,
                    progress=not args.no_progress)

    def num(value, digits):  # fixed decimals (format_table's 2 would hide millimetres)
        return None if value is None else f"{value:.{digits}f}"

    def count(value):  # a set's counts are whole, the mean row's need not be
        return None if value is None else str(value) if isinstance(value, int) else f"{value:.1f}"

    def row(label, name, side, ratio):
        st = side["stages"]
        a2pm = name == "a2pm"
        return [label, "a2pm" if a2pm else "COLMAP",
                f"{count(side['n_registered'])} / {count(side['n_images'])}",
                count(side["n_models"]), count(side["n_points3d"]),
                num(side["position_error_median"], 4), num(side["position_error_pct"], 3),
                num(side["rotation_error_median_deg"], 3), num(st.get("extraction"), 1),
                num(st["matching"], 1), num(st.get("export"), 1), num(st["mapping"], 1),
                num(side["seconds"], 1), num(ratio["seconds"], 2) if a2pm else None,
                num(ratio["position_error"], 2) if a2pm else None]
    sides = ("a2pm", "colmap")
    rows = [row(r["set"], side, r[side], r["ratio"]) for r in out["sets"] for side in sides]
    if "mean" in out:
        rows += [row("mean", side, out["mean"][side], out["mean"]["ratio"]) for side in sides]
    print(f"a2pm: {conf['matcher']}, area {conf['area']}, size {conf['size']}, "
          f"{conf['matcher_conf']}; pairs {out['pairs']}")
    print(format_table(["set", "side", "registered", "models", "3D points", "pos. err. m",
                        "% extent", "rot. err. deg", "extraction s", "matching s", "export s",
                        "mapping s", "total s", "x COLMAP s", "x COLMAP err"], rows))
    for r in out["sets"]:
        if not r["colmap"]["same_pairs"]:
            print(f"{r['set']}: COLMAP's database holds other pairs than a2pm's "
                  f"({r['colmap']['n_pairs_matched']} against {r['a2pm']['n_pairs_matched']})")
    print("extraction: a2pm's per-image step (with the models' loading), COLMAP's SIFT; "
          "errors: medians after a similarity fit to the truth")
    if args.json:
        write_json_atomic(args.json, out)
    return 0
