"""Command line: ``a2pm match IMAGE0 IMAGE1 [--viz out.png] [--json out.json]``, one pair.

Prints a one-line JSON summary (matches, inliers, pose kind, seconds per stage) on stdout.
``--json`` writes :func:`result_document`, the shape of the service's ``POST /v1/match``
answer (less its service-only keys: image ids, versions, worker pid); ``--viz`` writes
:func:`a2pm.viz.draw_match`'s picture.  Both files are written atomically (a temporary file
beside the target, then a rename).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, InputError

__all__ = ["register", "parse_K", "result_document"]

_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


def parse_K(text: str | None, field: str) -> np.ndarray | None:
    """``fx,fy,cx,cy`` or the 9 numbers of a 3x3 matrix (row by row; commas, spaces or
    brackets between them) as a 3x3 array; a ``ConfigError`` naming ``field`` otherwise."""
    if text is None:
        return None
    parts = [p for p in text.replace("[", " ").replace("]", " ").replace(",", " ").split() if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--{field}: expected numbers, got {text!r}", field=field) from None
    if len(values) == 4:
        fx, fy, cx, cy = values
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if len(values) == 9:
        return np.array(values).reshape(3, 3)
    raise ConfigError(f"--{field}: expected fx,fy,cx,cy or 9 numbers, got {len(values)}",
                      field=field)


def _f(x):
    return None if x is None or not np.isfinite(x) else float(x)


def result_document(result, image0: np.ndarray, image1: np.ndarray,
                    K0=None, K1=None) -> dict:
    """A ``MatchResult`` as the JSON document of the service's ``POST /v1/match`` answer:
    ``image0``/``image1`` (width, height, channels), ``matches`` (count, points0, points1,
    confidence), ``areas`` (box0, box1, score, matches, inliers, kept, status, mean_sampson,
    consistency, window0, window1), ``screened_out`` (box0, box1, score, direction: the
    proposals the support screen dropped), ``n_area_pairs``, ``fallback_used``, ``area_used``,
    ``auto_reason``, ``pose``
    (model, R, t, F, n_inliers, inlier_mask), ``cache_hits``, ``settings`` (with K0/K1 when
    given) and ``timings`` (seconds per stage)."""
    m = result.matches
    pose = {"model": "essential" if K0 is not None else "fundamental",
            "R": None, "t": None, "F": None, "inlier_mask": None}
    mask = None
    if result.pose is not None:
        mask = np.asarray(result.pose.inliers, dtype=bool)
        pose.update(R=result.pose.R.tolist(), t=np.asarray(result.pose.t).reshape(3).tolist())
    elif result.F is not None:
        mask = np.asarray(result.F_inliers, dtype=bool)
        pose.update(F=result.F.tolist())
    pose.update(n_inliers=0 if mask is None else int(mask.sum()),
                inlier_mask=None if mask is None else mask.tolist())
    settings = dict(result.settings)
    if K0 is not None:
        settings.update(K0=np.asarray(K0).tolist(), K1=np.asarray(K1).tolist())

    def meta(img):
        return {"width": int(img.shape[1]), "height": int(img.shape[0]),
                "channels": 1 if img.ndim == 2 else 3}

    def area(r):
        return {"box0": list(map(float, r.box0)), "box1": list(map(float, r.box1)),
                "score": _f(r.score), "matches": int(r.n_matches), "inliers": int(r.n_inliers),
                "kept": bool(r.kept), "status": r.status, "mean_sampson": _f(r.mean_sampson),
                "consistency": _f(r.consistency),
                "window0": r.window0 and list(map(float, r.window0)),
                "window1": r.window1 and list(map(float, r.window1))}

    return {"image0": meta(image0), "image1": meta(image1),
            "matches": {"count": len(m), "points0": m.points0.tolist(),
                        "points1": m.points1.tolist(), "confidence": m.confidence.tolist()},
            "areas": [area(r) for r in result.areas],
            "screened_out": [{"box0": list(map(float, p.box0)), "box1": list(map(float, p.box1)),
                              "score": _f(p.score), "direction": p.direction}
                             for p in result.screened_out],
            "n_area_pairs": int(result.n_area_pairs), "fallback_used": bool(result.fallback_used),
            "area_used": result.area_used, "auto_reason": result.auto_reason,
            "pose": pose, "cache_hits": dict(result.cache_hits), "settings": settings,
            "timings": {k: float(v) for k, v in result.timings.items()}}


def _positive(text: str) -> int:
    from .eval.cli import positive_int
    return positive_int(text)


def register(commands, bench) -> None:
    p = commands.add_parser("match", help="match one image pair; print a summary, draw it")
    p.add_argument("image0", help="image file 0")
    p.add_argument("image1", help="image file 1")
    p.add_argument("--area", help="area method: none, dmesa, mesa or auto (default: the "
                   "pipeline's)")
    p.add_argument("--auto-conf", metavar="JSON", help="with --area auto: the rule's settings, "
                   "e.g. '{\"min_inliers\": 200}' (a2pm/auto_area.py)")
    p.add_argument("--matcher", help="point matcher (default: the pipeline's)")
    p.add_argument("--size", type=_positive, help="the point matcher's input size (px)")
    p.add_argument("--K0", metavar="fx,fy,cx,cy", help="intrinsics of image 0: fx,fy,cx,cy or "
                   "9 numbers (with --K1: a relative pose; without: a fundamental matrix)")
    p.add_argument("--K1", metavar="fx,fy,cx,cy", help="intrinsics of image 1")
    p.add_argument("--max-matches", type=_positive, help="keep the most confident N matches")
    p.add_argument("--viz", metavar="OUT.png", help="draw the areas and matches (.png or .jpg)")
    p.add_argument("--viz-width", type=_positive, default=1600,
                   help="the picture's width at most (px, default 1600)")
    p.add_argument("--viz-lines", type=_positive, default=500,
                   help="match lines drawn at most (default 500)")
    p.add_argument("--inliers-only", action="store_true", help="draw only the inliers' lines")
    p.add_argument("--json", metavar="OUT.json", help="write the result (the /v1/match shape)")
    p.add_argument("--no-cache", action="store_true",
                   help="compute everything (default: the content-addressed cache, "
                        "$A2PM_CACHE_DIR or ~/.cache/a2pm)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    p.set_defaults(func=_match)


def _match(args) -> int:
    from .cache import Cache
    from .image_io import read_image
    from .pipeline import Pipeline
    from .viz import draw_match

    from .auto_area import parse_auto_conf
    K0, K1 = parse_K(args.K0, "K0"), parse_K(args.K1, "K1")
    auto_conf = parse_auto_conf(args.auto_conf)
    viz = Path(args.viz) if args.viz else None
    if viz is not None and viz.suffix.lower() not in _IMAGE_EXT:
        raise ConfigError(f"--viz: cannot write {viz.suffix or 'an extension-less'} files; "
                          "use .png or .jpg", field="viz")
    image0, image1 = read_image(args.image0, "image0"), read_image(args.image1, "image1")
    cache = Cache.disabled() if args.no_cache else Cache()
    try:
        result = Pipeline(device=args.device, cache=cache).match(
            image0, image1, area=args.area, matcher=args.matcher, K0=K0, K1=K1, size=args.size,
            max_matches=args.max_matches, auto_conf=auto_conf)
    finally:
        close = getattr(cache, "close", None)
        if close is not None:
            close()
    doc = result_document(result, image0, image1, K0, K1)
    if args.json:
        from .atomic import write_bytes_atomic, write_json_atomic
        write_json_atomic(args.json, doc)
    if viz is not None:
        picture = cv2.cvtColor(draw_match(image0, image1, result, max_lines=args.viz_lines,
                                          inliers_only=args.inliers_only,
                                          max_width=args.viz_width), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, 85] if viz.suffix.lower() in (".jpg", ".jpeg") \
            else [cv2.IMWRITE_PNG_COMPRESSION, 9] if viz.suffix.lower() == ".png" else []
        ok, data = cv2.imencode(viz.suffix.lower(), picture, params)
        if not ok:
            raise InputError(f"--viz: cannot encode {viz}", field="viz")
        write_bytes_atomic(viz, data.tobytes())
    summary = {"matches": doc["matches"]["count"], "inliers": doc["pose"]["n_inliers"],
               "pose": doc["pose"]["model"] if doc["pose"]["inlier_mask"] is not None else "none",
               "area": result.settings.get("area"), "area_used": result.area_used,
               "matcher": result.settings.get("matcher"),
               "area_pairs_kept": sum(1 for a in result.areas if a.kept),
               "fallback_used": bool(result.fallback_used),
               "timings": {k: round(float(v), 4) for k, v in result.timings.items()},
               "viz": str(viz) if viz else None, "json": args.json}
    print(json.dumps(summary))
    return 0
