"""``a2pm match-pairs`` and ``a2pm sfm`` (``a2pm bench pairs``: a2pm.bench.cli)."""

from __future__ import annotations

import json

from ..errors import InputError

__all__ = ["register", "pair_flags", "pair_source_flags", "engine_flags", "mapping_flag",
           "mapping_conf"]


def pair_flags(p) -> None:
    """The pair verification and rotation flags (a2pm sfm, a2pm map build)."""
    p.add_argument("--estimator", choices=("opencv", "poselib"),
                   help="pair verification: opencv (MAGSAC++, the default) or poselib")
    p.add_argument("--estimator-threshold", type=float, metavar="PX",
                   help="its inlier threshold at the matching size (default: the estimator's)")
    p.add_argument("--rotations", metavar="A,A,...",
                   help="in-plane turns (deg) of a pair's second image to try when upright "
                        "matching fails, e.g. 0,180 (default 0: upright only)")


def pair_source_flags(p) -> None:
    """Which pairs (a2pm match-pairs, a2pm sfm, a2pm map build): --exhaustive, or any of
    --pairs, --sequential and --retrieval together (their union)."""
    p.add_argument("--pairs", metavar="pairs.txt",
                   help="one pair of image names per line, separated by a space")
    p.add_argument("--exhaustive", action="store_true",
                   help="all pairs (the default when no other pair flag is given)")
    p.add_argument("--sequential", type=int, metavar="N",
                   help="each image (by sorted name) with the next N (video)")
    p.add_argument("--retrieval", type=int, metavar="N",
                   help="each image with its N nearest by the retrieval descriptor (VLAD over "
                        "its local features); with --sequential: neighbours plus loop closures")


def engine_flags(p) -> None:
    """Who matches (a2pm match-pairs, a2pm sfm, a2pm map build)."""
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: this process (default); ray: Ray tasks on a cluster, the "
                        "results written here")
    p.add_argument("--address", metavar="ADDR",
                   help="with --engine ray: the cluster (auto, host:6379, ray://host:10001); "
                        "default $RAY_ADDRESS, else a local cluster started for the run")
    p.add_argument("--workers", type=int, default=None,
                   help="requests in flight with --server (default 4); Ray actors with "
                        "--engine ray (default: one per 2 CPUs of the cluster); local "
                        "matching runs one pair at a time on every core")


def _setting(text: str):
    import argparse
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        return key.strip(), value


def mapping_flag(p) -> None:
    """``--mapping KEY=VALUE`` (a2pm sfm, a2pm map build)."""
    p.add_argument("--mapping", action="append", type=_setting, metavar="KEY=VALUE",
                   help="a setting of a2pm.sfm.reconstruction (repeatable), e.g. "
                        "method=global (pycolmap's global mapper) or mapper.init_min_tri_angle=8")


def mapping_conf(settings) -> dict | None:
    """``--mapping``'s (key, value) pairs as a2pm.sfm's ``mapping`` conf: a2pm's own
    settings by name, anything else a pycolmap option path under ``options``."""
    if not settings:
        return None
    from .reconstruction import default_conf as known
    mapping: dict = {}
    for key, value in settings:
        if key in known:
            mapping[key] = value
        else:
            mapping.setdefault("options", {})[key] = value
    return mapping


def _common(p, defaults) -> None:
    p.add_argument("--images", required=True, metavar="DIR",
                   help="the images folder; image names are paths relative to it")
    p.add_argument("--out", required=True, metavar="OUT_DIR",
                   help="database.db, features.h5, matches.h5, pairs.txt (and the stored pair "
                        "matches, so that a second run resumes)")
    p.add_argument("--cameras", metavar="cameras.jsonl",
                   help="intrinsics per image (K; R, t optional ground truth); without it "
                        "fundamental matrices, and COLMAP estimates the focal length")
    pair_source_flags(p)
    p.add_argument("--preset", default="default", help="named settings: "
                   "default, xfeat, dmesa, dmesa-xfeat, fast (a2pm.sfm.presets)")
    p.add_argument("--area", help=f"area method: none, dmesa, mesa (default {defaults['area']})")
    p.add_argument("--matcher", help=f"point matcher (default {defaults['matcher']})")
    p.add_argument("--size", type=int, help=f"matching size, longer side (default {defaults['size']})")
    p.add_argument("--max-keypoints", type=int, metavar="N",
                   help="the point matcher's keypoints per image (its default otherwise)")
    pair_flags(p)
    p.add_argument("--grid", type=float, dest="grid_px", metavar="PX",
                   help=f"keypoint merge grid in pixels at the matching size "
                        f"(default {defaults['grid_px']}; 0: exact coordinates only)")
    p.add_argument("--server", metavar="URL", help="match through a running a2pm service")
    p.add_argument("--api-key", help="the service's API key (with --server)")
    engine_flags(p)
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, ... (local matching)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace what OUT_DIR holds from other settings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _kwargs(args) -> dict:
    from .match import parse_rotations
    from .run import resolve_conf
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}", field="workers")
    conf = resolve_conf(args.preset, area=args.area, matcher=args.matcher, size=args.size,
                        grid_px=args.grid_px, rotations=parse_rotations(args.rotations),
                        estimator=args.estimator, estimator_threshold=args.estimator_threshold,
                        mapping=mapping_conf(getattr(args, "mapping", None)))
    if args.max_keypoints is not None:
        conf = resolve_conf(conf, matcher_conf={**conf["matcher_conf"],
                                                "max_keypoints": args.max_keypoints})
    pipeline = None
    if not args.server and args.engine == "local":
        from ..cache import Cache
        from ..pipeline import Pipeline
        pipeline = Pipeline(device=args.device, cache=Cache())
    return dict(conf=conf, images=args.images, out=args.out, cameras=args.cameras,
                pairs=args.pairs, exhaustive=args.exhaustive, sequential=args.sequential,
                retrieval=args.retrieval, server=args.server, workers=args.workers,
                engine=args.engine, address=args.address, overwrite=args.overwrite,
                progress=not args.no_progress, pipeline=pipeline, api_key=args.api_key)


def _match_pairs(args) -> int:
    from .run import match_pairs
    done = match_pairs(**_kwargs(args))
    keys = ("n_pairs", "n_matched", "n_skipped", "images", "keypoints", "matches",
            "inlier_matches", "verified_pairs", "pairs_per_second", "seconds", "timings",
            "engine", "workers")
    print(json.dumps({k: done[k] for k in keys}))
    return 0


def _sfm(args) -> int:
    from .run import sfm
    print(json.dumps(sfm(**_kwargs(args)), indent=1))
    return 0


def register(commands, bench) -> None:
    from .run import default_conf
    p = commands.add_parser("match-pairs", help="match a pair list; COLMAP database and hloc files")
    _common(p, default_conf)
    p.set_defaults(func=_match_pairs)
    p = commands.add_parser("sfm", help="match-pairs, then pycolmap's mapping")
    _common(p, default_conf)
    mapping_flag(p)
    p.set_defaults(func=_sfm)
