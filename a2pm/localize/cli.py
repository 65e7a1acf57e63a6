"""``a2pm map build|import|info|pack|unpack`` and ``a2pm localize`` (``a2pm bench localize`` and
``a2pm bench retrieval`` are in a2pm.bench.cli; they take their flags from here)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from ..errors import InputError

__all__ = ["register"]


def pipeline(args):
    from ..cache import Cache
    from ..pipeline import Pipeline
    return Pipeline(device=args.device, cache=Cache())


def _sfm_overrides(args) -> dict:
    """The matching flags as overrides of a2pm.sfm's conf (None: the preset's)."""
    from ..sfm.match import parse_rotations
    out = {k: v for k, v in (("area", args.area), ("matcher", args.matcher), ("size", args.size),
                             ("grid_px", getattr(args, "grid_px", None)),
                             ("rotations", parse_rotations(getattr(args, "rotations", None))),
                             ("estimator", getattr(args, "estimator", None)),
                             ("estimator_threshold", getattr(args, "estimator_threshold", None)))
           if v is not None}
    if args.max_keypoints is not None:
        out["matcher_conf"] = {"max_keypoints": args.max_keypoints}
    return out


def _map_conf(args) -> dict:
    conf = {"preset": args.preset, "sfm": _sfm_overrides(args)}
    from ..sfm.cli import mapping_conf
    mapping = mapping_conf(getattr(args, "mapping", None))
    if mapping:
        conf["sfm"]["mapping"] = mapping
    if args.retrieval_clusters is not None:
        conf["retrieval"] = {"n_clusters": args.retrieval_clusters}
    return conf


def _build(args) -> int:
    from .maps import build
    if args.max_keypoints is not None and args.max_keypoints < 1:
        raise InputError("--max-keypoints must be positive", field="max_keypoints")
    out = build(args.images, args.out, cameras=args.cameras, conf=_map_conf(args),
                subset=args.subset, pairs=args.pairs, sequential=args.sequential,
                retrieval_pairs=args.retrieval, exhaustive=args.exhaustive, work=args.work,
                pipeline=pipeline(args), overwrite=args.overwrite,
                progress=not args.no_progress, engine=args.engine, address=args.address,
                workers=args.workers)
    print(json.dumps(_short(out), indent=1))
    return 0


def _short(info: dict) -> dict:
    return {**info, "models": [{k: v for k, v in m.items() if k != "images"}
                               for m in info["models"]]}


def _import(args) -> int:
    from .maps import import_model
    conf = {"preset": args.preset, "sfm": _sfm_overrides(args)}
    out = import_model(args.model, args.images, args.out, conf=conf, pipeline=pipeline(args),
                       overwrite=args.overwrite)
    print(json.dumps(_short(out), indent=1))
    return 0


def _info(args) -> int:
    from .maps import info, verify
    if args.verify:
        verify(args.map, checksums=True, exact=True)
    out = info(args.map)
    print(json.dumps(out if args.full else _short(out), indent=1))
    return 0


def _extend(args) -> int:
    """``a2pm map extend``: the map replaced by its grown version (or written to --out),
    under a lock beside it (a second extension of the same map is refused at once)."""
    from ..locks import Busy, exclusive
    from .extend import extend, read_new_images
    target = Path(args.map)
    images = read_new_images(args.images, args.cameras)
    lock = target.parent / f".{target.name}.a2pm-lock"
    try:
        with exclusive(lock):
            for stale in target.parent.glob(f".tmp-{target.name}.*"):  # a killed extension's
                shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
            out = extend(target, images, Path(args.out) if args.out else target,
                         conf={"localize": loc_conf(args)}, pipeline=pipeline(args),
                         progress=not args.no_progress)
    except Busy as busy:
        raise InputError(f"{target} is being extended by another a2pm map extend (pid "
                         f"{busy.holder or 'unknown'}); wait for it", field="map") from None
    print(json.dumps(out, indent=1))
    return 0 if out["added"] or not images else 1


def _pack(args) -> int:
    from .archive import pack
    print(pack(args.map, args.out))
    return 0


def _unpack(args) -> int:
    from .archive import unpack
    print(unpack(args.archive, args.out, overwrite=args.overwrite))
    return 0


def loc_conf(args) -> dict:
    conf = {k: v for k, v in (("k", args.k), ("area", args.area), ("matcher", args.matcher),
                              ("size", args.size), ("radius_px", args.radius),
                              ("max_error_px", args.max_error),
                              ("min_inliers", args.min_inliers),
                              ("covisibility", args.covisibility)) if v is not None}
    if args.max_keypoints is not None:
        conf["matcher_conf"] = {"max_keypoints": args.max_keypoints}
    return conf


def _query_K(q, cams):
    if q.K is not None:
        return q.K
    if cams is not None:
        cam = cams.get(q.path.resolve())
        return None if cam is None else cam.K
    return None


def _camera_lines(paths):
    if not paths:
        return None
    from ..sfm._io import read_camera_lines
    out = {}
    for p in paths:
        out.update(read_camera_lines(p))
    return out


def _localize(args) -> int:
    from tqdm.auto import tqdm

    from .files import ResultsWriter, read_queries
    from .localize import Localizer
    queries = read_queries(args.queries, args.subset)
    cams = _camera_lines(args.cameras)
    loc = Localizer(args.map, loc_conf(args), pipeline=pipeline(args))
    details = open(args.details, "a", encoding="utf-8") if args.details else None
    n_new = n_ok = 0
    try:
        with ResultsWriter(args.out) as out:
            todo = [q for q in queries if q.name not in out.done]
            loc.warm(progress=not args.no_progress)
            bar = tqdm(todo, desc="a2pm localize", unit="query", disable=args.no_progress)
            for q in bar:
                if args.viz:
                    from .viz import write_query
                    r, image, results = loc.localize_matches(q.path, K=_query_K(q, cams))
                    write_query(args.viz, q.name, image, r, results, loc.map)
                else:
                    r = loc.localize(q.path, K=_query_K(q, cams))
                n_new += 1
                if r["localized"]:
                    out.write(q.name, r)
                    n_ok += 1
                elif not args.no_progress:
                    tqdm.write(f"{q.name}: not localized: {r['reason']}", file=sys.stderr)
                if details:
                    details.write(json.dumps({"name": q.name, **r}) + "\n")
                    details.flush()
                bar.set_postfix(localized=f"{n_ok}/{n_new}")
    finally:
        if details:
            details.close()
    print(json.dumps({"queries": len(queries), "skipped": len(queries) - len(todo),
                      "localized": n_ok, "not_localized": n_new - n_ok, "out": str(args.out)}))
    return 0


def write_json(path, out) -> None:
    text = json.dumps(out, indent=1)
    if path:
        from ..atomic import write_text_atomic
        write_text_atomic(Path(path), text + "\n")
    print(text)


def _matching_flags(p, what: str) -> None:
    p.add_argument("--area", help=f"area method of the {what}: none, dmesa, mesa")
    p.add_argument("--matcher", help=f"point matcher of the {what}")
    p.add_argument("--size", type=int, help=f"matching size (longer side) of the {what}")
    p.add_argument("--max-keypoints", type=int, metavar="N",
                   help="the point matcher's keypoints per image")


def localize_flags(p, required: bool = True) -> None:
    from .localize import default_conf as d
    p.add_argument("--map", required=required, help="the map folder")
    p.add_argument("--queries", required=required, metavar="DIR|list.txt",
                   help="a folder of query images, or a list file (one path a line, relative "
                        "to the list, optionally with a COLMAP camera: PINHOLE W H fx fy cx cy)")
    p.add_argument("--cameras", action="append", metavar="cameras.jsonl",
                   help="intrinsics per query (repeatable); else EXIF, else inferred")
    p.add_argument("--subset", default="all", choices=("all", "even", "odd"),
                   help="only these positions of the sorted queries (the dev protocol: odd)")
    _matching_flags(p, "localization (default: the map's)")
    p.add_argument("--k", type=int, help=f"database images retrieved (default {d['k']})")
    p.add_argument("--covisibility", type=int, metavar="N",
                   help=f"add each retrieved image's N most covisible ones "
                        f"(default {d['covisibility']})")
    p.add_argument("--radius", type=float, metavar="PX",
                   help=f"a match lands on a map keypoint within PX (default {d['radius_px']})")
    p.add_argument("--max-error", type=float, metavar="PX",
                   help=f"PnP RANSAC threshold (default {d['max_error_px']})")
    p.add_argument("--min-inliers", type=int, help=f"default {d['min_inliers']}")
    p.add_argument("--details", metavar="OUT.jsonl",
                   help="also append every query's whole answer here, one JSON a line")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, ...")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(commands, bench) -> None:
    from ..sfm.run import default_conf as sfm_defaults
    m = commands.add_parser("map", help="build, import, inspect and pack localization maps")
    maps = m.add_subparsers(dest="map_command", required=True, parser_class=type(m))

    p = maps.add_parser("build", help="a2pm sfm on a folder of images, written as a map")
    p.add_argument("--images", required=True, metavar="DIR")
    p.add_argument("--cameras", action="append", metavar="cameras.jsonl",
                   help="intrinsics per image (repeatable: one file per scene)")
    p.add_argument("--out", required=True, metavar="MAP")
    p.add_argument("--subset", default="all", choices=("all", "even", "odd"),
                   help="only these positions of the sorted names (the dev protocol: even)")
    p.add_argument("--preset", default="default", help="a2pm sfm's named settings")
    _matching_flags(p, "map")
    p.add_argument("--grid", type=float, dest="grid_px", metavar="PX",
                   help=f"keypoint merge grid (default {sfm_defaults['grid_px']})")
    from ..sfm.cli import pair_flags
    pair_flags(p)
    from ..sfm.cli import engine_flags, pair_source_flags
    pair_source_flags(p)
    p.add_argument("--retrieval-pairs", type=int, dest="retrieval", metavar="N",
                   help=argparse.SUPPRESS)  # the flag's older name, before every command had it
    engine_flags(p)
    from ..sfm.cli import mapping_flag
    mapping_flag(p)
    p.add_argument("--retrieval-clusters", type=int, metavar="N", help="VLAD codewords")
    p.add_argument("--work", metavar="DIR", help="keep the matching here (resumable)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--device", default="auto")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_build)

    p = maps.add_parser("import", help="a map from a COLMAP or hloc model")
    p.add_argument("--model", required=True, action="append", metavar="sparse/0",
                   help="a model folder (repeatable), or a folder of numbered models")
    p.add_argument("--images", required=True, metavar="DIR")
    p.add_argument("--out", required=True, metavar="MAP")
    p.add_argument("--preset", default="default",
                   help="the matcher whose features index the map (a2pm sfm's presets)")
    _matching_flags(p, "retrieval features")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--device", default="auto")
    p.set_defaults(func=_import)

    p = maps.add_parser("info", help="what a map holds (JSON)")
    p.add_argument("map")
    p.add_argument("--verify", action="store_true", help="check every file's sha256 first")
    p.add_argument("--full", action="store_true", help="list every model's images too")
    p.set_defaults(func=_info)

    p = maps.add_parser("extend", help="add images to a map: each localized, registered, its "
                                       "new points triangulated and refined (the map's frame "
                                       "stays)")
    p.add_argument("map")
    p.add_argument("--images", required=True, metavar="DIR", help="the new images")
    p.add_argument("--cameras", action="append", metavar="cameras.jsonl",
                   help="their intrinsics (repeatable); else EXIF, else estimated")
    p.add_argument("--out", metavar="MAP",
                   help="write the grown map here (default: replace MAP, atomically)")
    from .localize import default_conf as d
    p.add_argument("--k", type=int, help=f"database images each new image is matched with "
                                         f"(default {d['k']})")
    p.add_argument("--min-inliers", type=int, help=f"default {d['min_inliers']}")
    for flag in ("area", "matcher", "size", "max_keypoints", "radius", "max_error",
                 "covisibility"):
        p.set_defaults(**{flag: None})
    p.add_argument("--device", default="auto")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_extend)

    p = maps.add_parser("pack", help="the map as a tar.gz the service accepts")
    p.add_argument("map")
    p.add_argument("--out", metavar="MAP.tar.gz")
    p.set_defaults(func=_pack)

    p = maps.add_parser("unpack", help="extract and verify a map archive")
    p.add_argument("archive")
    p.add_argument("--out", required=True, metavar="MAP")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_unpack)

    p = commands.add_parser("localize", help="localize query images in a map (hloc's results "
                                             "file, resumable)")
    localize_flags(p)
    p.add_argument("--out", required=True, metavar="poses.txt")
    p.add_argument("--viz", metavar="DIR",
                   help="draw each query's matches to its database images: "
                        "DIR/<query>/<retrieval rank>_<database image>.png (every query "
                        "this run tries, localized or not; a resumed run skips those done)")
    p.set_defaults(func=_localize)
