"""Step 3: localize a query image in a map.

query -> its global descriptor -> the ``k`` most similar database images (optionally
widened by covisibility) -> matches with each (:meth:`a2pm.pipeline.Pipeline.match`: any
matcher, ``area`` none / dmesa / mesa) -> 2D-3D correspondences -> the absolute pose with
pycolmap (``estimate_and_refine_absolute_pose``: LO-RANSAC on P3P, then a non-linear
refinement of the inliers) in the reconstruction with the most inliers.

The 2D-3D rule
    A match lands on the database image at a point ``p``; it becomes a correspondence
    when a keypoint of the map's image that has a 3D point lies within ``radius_px``
    pixels (of the database image) of ``p``: the nearest one (a KD-tree per image and
    reconstruction).  With the map's own matcher and size the database side of a match
    *is* one of the map's keypoints (the same extraction, merged on a 1 px grid at the
    matching size), so the radius only has to absorb that grid; other matchers and area
    crops land anywhere and the radius decides (measured: docs/localization.md).  A
    query point matched to the same 3D point through several database images counts once.
Intrinsics (``intrinsics_source``)
    ``"request"``: ``K`` given; ``"exif"``: a focal length from the image's EXIF
    (``FocalLengthIn35mmFilm``, or ``FocalLength`` with ``FocalPlaneXResolution``), the
    principal point at the centre; ``"inferred"``: COLMAP's prior of 1.2 x the longer side,
    and the focal length estimated by the RANSAC and refined with the pose.
Database side
    What a query needs of a database image (its features for the matcher and size, and for
    DMESA / MESA its segmentation, area graph and the area matcher's per-image products)
    is put into the pipeline's cache once (:meth:`Localizer.warm`: from the map's stored
    features when they are the matcher's, else computed), never per query.  A map built
    with another matcher than the request's works: that matcher's features are computed
    for the database images at the first warm-up and cached.
"""

from __future__ import annotations

import io
import logging
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError, InputError
from .maps import Map
from .retrieval import widen

__all__ = ["default_conf", "Localizer", "localize", "intrinsics_from_exif", "resolve_intrinsics",
           "RESULT_KEYS", "TIMING_KEYS"]

log = logging.getLogger(__name__)

default_conf = {
    # choice, measured (docs/localization.md, the sweeps of docs/runs/localize/): with the
    # best 1, 2, 3 or 5 retrieved images every Strecha query (and every query of the three-
    # scene map) is localized with the same errors (fountain 2.4-2.9 mm, 0.042-0.044 deg);
    # matching is the cost (one pair each), so 3: a retrieval miss to spare, 40 % less
    # matching than hloc's usual 5
    "k": 3,
    # choice: 0; retrieval already finds the covisible images on the dev sets (recall@k
    # 0.99-1.0), widening only adds matches
    "covisibility": 0,
    # choice, measured on the Strecha sets at k=2 (docs/localization.md): DMESA's median
    # positions are 0.4-0.8 mm better (fountain 2.2 vs 2.9, Herz-Jesus 4.3 vs 5.0, entry 12.6
    # vs 13.0 mm), its rotations the same (+-0.004 deg), for 4-5x the time a query (20-25 s
    # on 2 CPU cores); the project's rule (the best within 3 s a pair on 2 CPU cores, issue
    # 11) keeps plain matching; "dmesa" / "mesa" on request
    "area": "none",
    "matcher": None,        # None: the map's matcher (its features are already cached)
    "matcher_conf": None,   # None: the map's when the matcher is the map's, else its defaults
    "size": None,           # None: the map's matching size
    "max_matches": None,    # per database image (None: all)
    # choice, measured (docs/localization.md): 0.5 to 8 px give the same errors with plain
    # matching (the map's own keypoints: 99.7 % of the 2 px correspondences are already
    # within 0.5 px) and with DMESA (2.5-1.9-2.2 mm at 0.5-1-2 px, fountain, k=2); 2 px
    # absorbs the SfM merge grid (1 px at 1024 of a 1536 image) without reaching neighbours
    "radius_px": 2.0,
    # hloc's 12 px (localize_sfm), kept: 4 / 8 / 12 / 16 px give the same errors on every
    # dev set (the inliers are 95-99 % of the correspondences)
    "max_error_px": 12.0,
    # choice, measured (docs/localization.md, every localized query of docs/runs/localize/
    # on a right map): right poses have 133-1500 inliers (temple-ring 133-509, Strecha
    # 500-1500), wrong ones 31 (temple-ring's 0014 twice: its rolled neighbour 0003 matched
    # only turned together, or not retrieved at k=2), images of other places 0-13 (against
    # the fountain map: a temple view 6, a Herz-Jesus view 13, a black image 0); COLMAP's
    # abs_pose_min_num_inliers (30) let the 31 through, 50 keeps a margin on both sides
    "min_inliers": 50,
    "seed": 0,              # choice: RANSAC seeded, the same query gives the same pose
    # in-plane angles (None: the map's own ``rotations``, [0] for most maps): a database
    # image whose upright match lifts fewer correspondences than min_inliers is matched
    # with the query turned together (a map built with rotations holds, for an image
    # turned in its pair matching, keypoints detected on its turned copy, which an upright
    # match never finds again within radius_px), then turned against each other (a query
    # rolled against it); see _match.  Measured on temple-ring (docs/localization.md):
    # upright only, its rolled queries 0012, 0014, 0016 match 0013 and 0015 with 710-1225
    # matches and 0 correspondences; turned together only, query 0014 (rolled against its
    # neighbour 0003) gets 0 correspondences from 0003 and is localized wrong; with the
    # turns against each other, 158 pose inliers through 0003 and right (1.0 %, 1.6 deg)
    "rotations": None,
    "focal_prior": 1.2,     # COLMAP's prior focal length, x the longer side (inferred K)
}

#: the keys of a localization result (``localize``'s dict)
RESULT_KEYS = ("localized", "reason", "cam_from_world", "inliers", "n_correspondences",
               "db_images", "retrieved", "model", "intrinsics_source", "K", "timings")
#: the stages timed, seconds (``total`` is the whole call)
TIMING_KEYS = ("decode", "features", "retrieval", "matching", "correspondences", "pose",
               "total")

_EXIF_IFD = 0x8769
_TAGS = {"FocalLength": 0x920A, "FocalLengthIn35mmFilm": 0xA405,
         "FocalPlaneXResolution": 0xA20E, "FocalPlaneResolutionUnit": 0xA210,
         "ExifImageWidth": 0xA002, "ExifImageHeight": 0xA003}
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # EXIF FocalPlaneResolutionUnit -> mm


# ------------------------------------------------------------------------- intrinsics

def _exif_mapping(exif) -> dict:
    """EXIF tags by name from a mapping (names or numeric tags) or the image file's bytes."""
    if exif is None:
        return {}
    if isinstance(exif, (bytes, bytearray, memoryview)):
        from PIL import Image, UnidentifiedImageError
        try:
            with Image.open(io.BytesIO(bytes(exif))) as im:
                raw = im.getexif()
                tags = dict(raw)
                tags.update(raw.get_ifd(_EXIF_IFD))
        except (OSError, UnidentifiedImageError, ValueError):
            return {}
        exif = tags
    if not isinstance(exif, Mapping):
        raise InputError(f"exif must be a mapping of EXIF tags or the image file's bytes, got "
                         f"{type(exif).__name__}", field="exif")
    by_id = {v: k for k, v in _TAGS.items()}
    out = {}
    for key, value in exif.items():
        name = by_id.get(key, key) if isinstance(key, int) else key
        if name in _TAGS:
            try:
                out[name] = float(value)
            except (TypeError, ValueError):
                continue
    return out


def intrinsics_from_exif(exif, width: int, height: int) -> np.ndarray | None:
    """K from EXIF (mapping or image bytes), or None when it gives no usable focal length.

    ``FocalLengthIn35mmFilm`` f35: f = f35 / 43.27 x the image diagonal (the 35 mm
    frame's diagonal); else ``FocalLength`` (mm) x ``FocalPlaneXResolution`` (pixels per
    ``FocalPlaneResolutionUnit``), scaled when the file was resized from ``ExifImageWidth``.
    The principal point is the image centre."""
    tags = _exif_mapping(exif)
    f = None
    if tags.get("FocalLengthIn35mmFilm", 0) > 0:
        f = tags["FocalLengthIn35mmFilm"] / 43.2666 * float(np.hypot(width, height))
    elif tags.get("FocalLength", 0) > 0 and tags.get("FocalPlaneXResolution", 0) > 0:
        unit = _UNIT_MM.get(int(tags.get("FocalPlaneResolutionUnit", 2)))
        if unit:
            f = tags["FocalLength"] * tags["FocalPlaneXResolution"] / unit
            ew, eh = tags.get("ExifImageWidth"), tags.get("ExifImageHeight")
            if ew and eh and max(ew, eh) > 0:
                f *= max(width, height) / max(ew, eh)
    if f is None or not np.isfinite(f) or f <= 0:
        return None
    return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1]], np.float64)


def resolve_intrinsics(shape, K=None, exif=None, focal_prior: float = 1.2
                       ) -> tuple[np.ndarray, str]:
    """(K, source): the request's ``K``, else EXIF's, else the prior (to be refined)."""
    from ..geometry import check_intrinsics
    h, w = shape[:2]
    if K is not None:
        return check_intrinsics(K, "K"), "request"
    Ke = intrinsics_from_exif(exif, w, h)
    if Ke is not None:
        return Ke, "exif"
    f = focal_prior * max(w, h)
    return np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1]], np.float64), "inferred"


# ------------------------------------------------------------------------- the localizer

class _Timer:
    def __init__(self):
        self.timings = {k: 0.0 for k in TIMING_KEYS}

    @contextmanager
    def __call__(self, stage):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[stage] += time.perf_counter() - t0


def colmap_camera(K: np.ndarray, source: str, width: int, height: int, camera_id: int = 0):
    """The pycolmap camera of intrinsics ``K`` (ours: the top-left pixel's centre at 0):
    SIMPLE_PINHOLE when ``source`` is "inferred" (one focal length, to be refined), else
    PINHOLE; COLMAP's principal point is ours + 0.5."""
    import pycolmap
    if source == "inferred":
        cam = pycolmap.Camera.create_from_model_name(camera_id, "SIMPLE_PINHOLE", float(K[0, 0]),
                                                     width, height)
        cam.params = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5]
    else:
        cam = pycolmap.Camera.create_from_model_name(camera_id, "PINHOLE", float(K[0, 0]),
                                                     width, height)
        cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
    return cam


def _qvec(R: np.ndarray) -> list[float]:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0 (hloc / COLMAP order)."""
    import pycolmap
    x, y, z, w = pycolmap.Rotation3d(np.asarray(R, np.float64)).quat
    q = np.array([w, x, y, z])
    q = -q if q[0] < 0 else q
    return (q / np.linalg.norm(q)).tolist()


class Localizer:
    """A map, the localization settings and a pipeline, ready to localize queries.

    ``conf`` overrides :data:`default_conf`; ``pipeline``: an :class:`a2pm.pipeline.Pipeline`
    with a cache (default: one on :class:`a2pm.cache.Cache`'s default folder).  The
    database images' per-image products are put into the cache at :meth:`warm` (called
    on first use)."""

    def __init__(self, map: Map | str | os.PathLike, conf: Mapping | None = None,
                 pipeline=None):
        from ..point_matchers import get_matcher
        from ..sfm.match import check_options
        self.map = map if isinstance(map, Map) else Map.load(map)
        conf = dict(merge_conf(default_conf, conf, owner="localize"))
        s = self.map.settings
        if conf["matcher"] is None:
            conf["matcher"] = s["matcher"]
        if conf["matcher_conf"] is None:
            conf["matcher_conf"] = dict(s.get("matcher_conf") or {}) \
                if conf["matcher"] == s["matcher"] else {}
        if conf["size"] is None:
            conf["size"] = int(s["size"])
        if conf["rotations"] is None:
            conf["rotations"] = list(s.get("rotations") or [0])
        from ..sfm.match import check_rotations
        conf["rotations"] = list(check_rotations(conf["rotations"], 1))
        if not isinstance(conf["matcher_conf"], Mapping):
            raise ConfigError("matcher_conf must be a mapping", field="matcher_conf")
        # area, matcher, size (32..4096) and matcher_conf's keys, as a2pm sfm checks them
        check_options({k: conf[k] for k in ("area", "matcher", "size", "matcher_conf")})
        for key, low in (("k", 1), ("covisibility", 0), ("min_inliers", 4)):
            v = conf[key]
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ConfigError(f"{key} must be a whole number >= {low}, got {v!r}", field=key)
        for key in ("radius_px", "max_error_px", "focal_prior"):
            if not conf[key] > 0:
                raise ConfigError(f"{key} must be positive, got {conf[key]!r}", field=key)
        self.conf = conf
        if pipeline is None:
            from ..cache import Cache
            from ..pipeline import Pipeline
            pipeline = Pipeline(cache=Cache())
        if not pipeline.cache.enabled:
            raise ConfigError("localization needs a pipeline with a cache (the database "
                              "images' products are computed once and read back per query)",
                              field="pipeline")
        self.pipeline = pipeline
        self.matcher = get_matcher(conf["matcher"], conf["matcher_conf"],
                                   device=pipeline.device, cache=pipeline.cache)
        feats = self.map.index.features
        self.retrieval_matcher = get_matcher(feats["matcher"], feats["matcher_conf"],
                                             device=pipeline.device, cache=pipeline.cache)

    # -- warm-up ---------------------------------------------------------------------------
    def _warm_key(self) -> tuple:
        c = self.conf
        return (id(self.pipeline.cache), c["matcher"],
                repr(sorted(dict(self.matcher.conf).items())), c["size"], c["area"],
                tuple(c["rotations"]))

    def warm(self, progress: bool = False) -> dict:
        """Put every database image's products for this localizer's settings into the cache:
        ``{"images", "from_map", "computed", "cached", "seconds"}``."""
        from ..image_io import resize_longer
        from ..sfm.match import rotate_image
        t0 = time.perf_counter()
        out = {"images": len(self.map.names), "from_map": 0, "computed": 0, "cached": 0}
        if self._warm_key() in self.map.warmed:
            return {**out, "cached": len(self.map.names), "seconds": 0.0}
        pm, cache = self.matcher, self.pipeline.cache
        stored = self.map.manifest.get("features") or {}
        same = (pm.per_image_features and stored.get("matcher") == pm.name and
                stored.get("size") == self.conf["size"] and
                dict(stored.get("matcher_conf") or {}) == dict(pm.conf) and
                str(stored.get("version")) == str(pm.features_version))
        from tqdm.auto import tqdm
        for name in tqdm(self.map.names, desc="a2pm warm map", unit="image", disable=not progress):
            image = self.map.image(name)
            if pm.per_image_features:
                small = resize_longer(image, self.conf["size"])[0]
                key = pm.feature_key(small)
                if key in cache:
                    out["cached"] += 1
                else:
                    feats = self.map.stored_features(name) if same else None
                    if feats is not None:
                        cache.set(key, feats)
                        out["from_map"] += 1
                    else:
                        pm.prepare(small)
                        out["computed"] += 1
                for angle in self.conf["rotations"]:  # the turned copies: computed here too
                    if angle:
                        pm.prepare(resize_longer(rotate_image(image, angle), self.conf["size"])[0])
            if self.conf["area"] != "none":
                self.pipeline.graph(image)  # segmentation and area graph, cached
                self.pipeline.area_matcher(self.conf["area"]).prepare(image)
        self.map.warmed.add(self._warm_key())
        out["seconds"] = time.perf_counter() - t0
        return out

    # -- one query -------------------------------------------------------------------------
    def _read(self, image):
        """(decoded image, its encoded bytes when given as bytes or a path)."""
        from ..image_io import decode_image, read_image
        if isinstance(image, np.ndarray):
            return image, None
        if isinstance(image, (bytes, bytearray, memoryview)):
            data = bytes(image)
            return decode_image(data, field="image"), data
        if isinstance(image, (str, os.PathLike)):
            path = Path(image)
            img = read_image(path, field="image")
            return img, path.read_bytes()
        raise InputError(f"image must be an array, encoded bytes or a path, got "
                         f"{type(image).__name__}", field="image")

    def localize(self, image, K=None, exif=None) -> dict:
        """Localize one query (a uint8 array, encoded bytes or a path).  Returns a JSON-ready
        dict with :data:`RESULT_KEYS`:

        - ``localized`` (bool), ``reason`` (why not, else None);
        - ``cam_from_world``: ``R`` (3 x 3), ``t`` (3), ``qvec`` (w, x, y, z): x_cam = R X + t
          in the reconstruction's frame (None when not localized);
        - ``inliers``: the pose's inlier correspondences; ``n_correspondences``: the 2D-3D
          correspondences in the chosen reconstruction;
        - ``db_images``: per matched database image ``name``, ``matches``,
          ``correspondences`` and ``inliers`` (its contribution), most inliers first;
        - ``retrieved``: the database images matched, ``name`` and retrieval ``score``
          (None for those added by covisibility), in rank order;
        - ``model``: the reconstruction's id in the map; ``intrinsics_source``: request,
          exif or inferred; ``K``: the intrinsics used (the refined focal length when
          inferred); ``timings``: seconds per stage (:data:`TIMING_KEYS`).
        """
        return self._answer(self._query(image, K, exif))

    def localize_matches(self, image, K=None, exif=None) -> tuple[dict, np.ndarray, dict]:
        """:meth:`localize`'s answer, the decoded query image and, per matched database image
        (by name), the pipeline's :class:`~a2pm.pipeline.MatchResult` of the query (image 0)
        with it (image 1): what ``a2pm localize --viz`` draws."""
        q = self._query(image, K, exif, keep=True)
        return self._answer(q), q["image"], q["results"]

    def _query(self, image, K=None, exif=None, keep: bool = False) -> dict:
        """Decode, intrinsics, retrieval and matching: everything before the 2D-3D step
        (``keep``: with the decoded query ``image`` and the whole match ``results`` too)."""
        from ..image_io import check_image, resize_longer
        timer = _Timer()
        t_all = time.perf_counter()
        with timer("decode"):
            img, data = self._read(image)
            img = check_image(img, "image")
        K, source = resolve_intrinsics(img.shape, K, exif if exif is not None else data,
                                       self.conf["focal_prior"])
        self.warm()
        c = self.conf
        with timer("features"):
            rp = self.retrieval_matcher
            local = rp.features(resize_longer(img, int(self.map.index.features["size"]))[0])
        with timer("retrieval"):
            ranked = self.map.index.search(self.map.index.describe(local["descriptors"]), c["k"])
            names = [n for n, _ in ranked]
            if c["covisibility"]:
                names = widen(names, self.map.covisibility(), c["covisibility"])
            scores = dict(ranked)
        results, matches = {}, {}
        with timer("matching"):
            for name in names:
                results[name], matches[name] = self._match(img, name)
        out = {"shape": img.shape, "K": K, "source": source, "names": names,
               "retrieved": [{"name": n, "score": scores.get(n)} for n in names],
               "matches": matches, "timer": timer, "t0": t_all}
        return {**out, "results": results, "image": img} if keep else out

    def _match(self, query: np.ndarray, name: str):
        """The upright match of the query with database image ``name`` (its
        :class:`~a2pm.pipeline.MatchResult`) and the matches to lift to 3D.

        With more ``rotations`` than 0 the combinations (query turned by a, database image
        by b) are matched in stages, each while the matches so far lift fewer 2D-3D
        correspondences than ``min_inliers`` (the fewest a pose is accepted with): the
        upright pair, then both turned together (a == b: the database image's keypoints
        detected on its turned copies), then turned against each other (a != b: a query
        rolled against the database image).  Every stage's matches are put back into each
        image's own pixels and kept."""
        import dataclasses

        from ..point_matchers.base import Matches
        from ..sfm.match import rotate_image, unrotate_points
        c = self.conf
        db = self.map.image(name)
        options = dict(area=c["area"], matcher=c["matcher"], size=c["size"],
                       matcher_conf=c["matcher_conf"] or None, max_matches=c["max_matches"])
        upright = self.pipeline.match(query, db, **options)
        parts = [upright.matches]
        (h0, w0), (h1, w1) = query.shape[:2], db.shape[:2]
        angles = c["rotations"]
        stages = ([(a, a) for a in angles if a],
                  [(a, b) for a in angles for b in angles if a != b])
        for stage in stages:
            if sum(self._lifted(name, m) for m in parts) >= c["min_inliers"]:
                break
            for a, b in stage:
                m = self.pipeline.match(rotate_image(query, a), rotate_image(db, b),
                                        **options).matches
                parts.append(dataclasses.replace(
                    m, points0=unrotate_points(m.points0, a, w0, h0),
                    points1=unrotate_points(m.points1, b, w1, h1)))
        if len(parts) == 1:
            return upright, upright.matches
        return upright, Matches(np.concatenate([p.points0 for p in parts]),
                                np.concatenate([p.points1 for p in parts]),
                                np.concatenate([p.confidence for p in parts]))

    def _lifted(self, name: str, m) -> int:
        """How many of the matches ``m`` land on a 3D point of database image ``name`` (in
        the reconstruction where most do)."""
        best = 0
        for model in self.map.models_of(name):
            tree, pids, _ = self.map.landmarks(name, model)
            if len(pids) and len(m):
                d, _ = tree.query(m.points1, k=1, distance_upper_bound=self.conf["radius_px"])
                best = max(best, int(np.isfinite(d).sum()))
        return best

    def _answer(self, q: dict, radius_px: float | None = None,
                max_error_px: float | None = None) -> dict:
        """The 2D-3D correspondences and the pose of a matched query (``_query``'s)."""
        c = self.conf
        timer, names, matches, K = q["timer"], q["names"], q["matches"], q["K"]
        with timer("correspondences"):
            per_model = self._correspondences(names, matches,
                                              c["radius_px"] if radius_px is None else radius_px)
        result = {"localized": False, "reason": None, "cam_from_world": None, "inliers": 0,
                  "n_correspondences": 0, "model": None, "intrinsics_source": q["source"],
                  "K": K.tolist(), "retrieved": q["retrieved"],
                  "db_images": [{"name": n, "matches": len(matches[n]), "correspondences": 0,
                                 "inliers": 0} for n in names]}
        with timer("pose"):
            best = None
            for model, corr in per_model.items():
                est = self._pose(q["shape"], K, q["source"], corr,
                                 c["max_error_px"] if max_error_px is None else max_error_px)
                if est is not None and (best is None or est["inliers"] > best["inliers"]):
                    best = {**est, "model": model, "corr": corr}
        n_corr = max((len(v["pid"]) for v in per_model.values()), default=0)
        if best is None or best["inliers"] < c["min_inliers"]:
            have = 0 if best is None else best["inliers"]
            n_matches = sum(len(m) for m in matches.values())
            result["n_correspondences"] = n_corr if best is None else len(best["corr"]["pid"])
            result["reason"] = (
                f"too few 2D-3D correspondences ({n_corr}, from {n_matches} matches with "
                f"{len(names)} database images)" if best is None else
                f"too few inliers ({have}, need {c['min_inliers']})")
            result["inliers"] = have
        else:
            corr = best["corr"]
            counts = np.bincount(corr["src"][best["mask"][corr["inverse"]]], minlength=len(names))
            all_counts = np.bincount(corr["src"], minlength=len(names))
            for j, row in enumerate(result["db_images"]):
                row["inliers"], row["correspondences"] = int(counts[j]), int(all_counts[j])
            result["db_images"].sort(key=lambda r: (-r["inliers"], r["name"]))
            R, t = best["R"], best["t"]
            result.update(localized=True, inliers=int(best["inliers"]),
                          n_correspondences=int(len(corr["pid"])), model=int(best["model"]),
                          K=best["K"].tolist(),
                          cam_from_world={"R": R.tolist(), "t": t.tolist(), "qvec": _qvec(R)})
        timer.timings["total"] = time.perf_counter() - q["t0"]
        result["timings"] = {k: round(v, 4) for k, v in timer.timings.items()}
        return {k: result[k] for k in RESULT_KEYS}

    def _correspondences(self, names, matches, r: float) -> dict[int, dict]:
        """Per reconstruction: unique (query point, 3D point) pairs ``q``, ``X``, ``pid`` and,
        over all before de-duplication, the database image each came from (``src``) and its
        unique row (``inverse``)."""
        acc: dict[int, list] = {}
        for j, name in enumerate(names):
            m = matches[name]
            if not len(m):
                continue
            for model in self.map.models_of(name):
                tree, pids, xyz = self.map.landmarks(name, model)
                if not len(pids):
                    continue
                d, idx = tree.query(m.points1, k=1, distance_upper_bound=r)
                ok = np.isfinite(d)
                if ok.any():
                    acc.setdefault(model, []).append(
                        (m.points0[ok], xyz[idx[ok]], pids[idx[ok]], np.full(ok.sum(), j)))
        out = {}
        for model, parts in acc.items():
            q = np.concatenate([p[0] for p in parts])
            X = np.concatenate([p[1] for p in parts])
            pid = np.concatenate([p[2] for p in parts])
            src = np.concatenate([p[3] for p in parts])
            key = np.column_stack([np.round(q * 4), pid]).astype(np.int64)
            _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
            out[model] = {"q": q[first], "X": X[first], "pid": pid[first], "src": src,
                          "inverse": inverse.reshape(-1)}
        return out

    def _pose(self, shape, K, source, corr, max_error: float) -> dict | None:
        import pycolmap
        if len(corr["pid"]) < 4:
            return None
        h, w = shape[:2]
        inferred = source == "inferred"
        cam = colmap_camera(K, source, w, h)
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.estimate_focal_length = inferred
        est.ransac.max_error = float(max_error)
        est.ransac.random_seed = int(self.conf["seed"])
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = inferred
        ref.refine_extra_params = False
        r = pycolmap.estimate_and_refine_absolute_pose(
            np.asarray(corr["q"], np.float64) + 0.5, np.asarray(corr["X"], np.float64), cam,
            est, ref)
        if r is None:
            return None
        pose = r["cam_from_world"]
        K_out = K.copy()
        if inferred:
            K_out[0, 0] = K_out[1, 1] = float(cam.params[0])
        return {"R": np.asarray(pose.rotation.matrix()),
                "t": np.asarray(pose.translation).reshape(3),
                "inliers": int(r["num_inliers"]), "mask": np.asarray(r["inlier_mask"], bool),
                "K": K_out}


def localize(map: Map | str | os.PathLike, image, K=None, exif=None,
             conf: Mapping[str, Any] | None = None, pipeline=None) -> dict:
    """One query against ``map`` (see :meth:`Localizer.localize` for the answer's keys).  The
    database images are warmed into ``pipeline``'s cache once per map, settings and cache,
    so calling this per query with the same ``Map`` and ``pipeline`` costs no warm-up after
    the first."""
    return Localizer(map, conf, pipeline).localize(image, K=K, exif=exif)
