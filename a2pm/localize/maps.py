"""Step 1: the map folder: build it from images (a2pm's SfM), import a COLMAP / hloc model,
load it, describe it.

A map is a self-contained folder (format ``a2pm-map``, :data:`FORMAT_VERSION`)::

    MAP/map.json              the manifest: format and version, the settings the map was
                              built with, its reconstructions, its images, and every other
                              file with its size and sha256 ("files")
    MAP/images/NAME           the database images themselves (copied), by their names
    MAP/models/I/             reconstruction I (COLMAP binary: cameras, images, points3D,
                              rigs, frames), largest first; a map holds every
                              reconstruction of its images (disconnected scenes)
    MAP/keypoints.h5          per database image NAME: ``NAME/keypoints`` (K x 2 float32,
                              pixels of the image, the top-left pixel's centre at (0, 0)) and
                              ``NAME/point3D_ids`` (n_models x K int64: the keypoint's 3D
                              point in reconstruction I, -1 for none)
    MAP/retrieval.npz         the retrieval index (:class:`~.retrieval.RetrievalIndex`)
    MAP/features.h5           per database image, the local features of the map's matcher
                              (``extract``'s arrays at the map's size), so that a fresh
                              machine fills its cache from the map instead of extracting

Only images registered in some reconstruction are kept (the others cannot take part in a
localization); ``map.json`` lists the rest under ``unregistered``.  Every file is written
to a temporary folder beside ``MAP`` and the folder renamed into place, so a failed build
leaves no half-written map.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path, PurePosixPath
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import A2PMError, ConfigError, InputError
from .retrieval import RetrievalIndex, covisibility_counts

__all__ = ["FORMAT", "FORMAT_VERSION", "MANIFEST", "default_conf", "Map", "build", "import_model",
           "info", "verify", "check_name", "sha256_file", "select_subset"]

log = logging.getLogger(__name__)

FORMAT = "a2pm-map"
FORMAT_VERSION = 1
MANIFEST = "map.json"
COLMAP_OFFSET = 0.5  # COLMAP's keypoints: the top-left pixel's corner at (0, 0); ours its centre

default_conf = {
    # a preset of a2pm.sfm (a2pm.sfm.presets) and overrides of a2pm.sfm.default_conf: the
    # map is built by a2pm sfm's own steps (ALIKED+LightGlue at 1024 px by default)
    "preset": "default",
    "sfm": {},
    "retrieval": {},        # overrides of a2pm.localize.retrieval.default_conf
    # choice: the database images' local features go into the map (about 1 MB an image for
    # ALIKED's 2048 x 128), so a machine that unpacks it needs no extraction to warm up
    "store_features": True,
}


# ----------------------------------------------------------------------------- helpers

def _fault(reason: str, message: str, field: str = "map") -> InputError:
    """An InputError with ``reason`` (not_a_map, checksum, unsafe_path) for the archive's
    refusals (:mod:`.archive`)."""
    exc = InputError(message, field=field)
    exc.reason = reason
    return exc


def check_name(name: str, field: str = "map") -> str:
    """An image or file name inside a map: relative, ``/``-separated, no ``..``."""
    p = PurePosixPath(name)
    if (not name or "\\" in name or "\0" in name or p.is_absolute() or
            any(part in ("..", "") for part in name.split("/")) or name.startswith("./")):
        raise _fault("unsafe_path", f"unsafe name {name!r}: names must be relative paths "
                     "without '..'", field=field)
    return name


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def select_subset(names: Sequence[str], subset: str) -> list[str]:
    """``all``, or the ``even`` / ``odd`` positions of the sorted names (the dev protocol:
    a map of the even images, queries the odd ones)."""
    names = sorted(names)
    if subset == "all":
        return names
    if subset in ("even", "odd"):
        return names[0 if subset == "even" else 1::2]
    raise ConfigError(f"unknown subset {subset!r}; allowed: all, even, odd", field="subset")


def _registered(rec) -> list:
    return sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)


def _model_keypoints(models: Sequence) -> tuple[dict, dict]:
    """Per registered image: its keypoints (ours: COLMAP's - 0.5) and point3D ids per model."""
    keypoints: dict[str, np.ndarray] = {}
    ids: dict[str, np.ndarray] = {}
    for m, rec in enumerate(models):
        for im in _registered(rec):
            pts = np.array([p.xy for p in im.points2D], np.float64).reshape(-1, 2) - COLMAP_OFFSET
            p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D],
                           np.int64)
            if im.name not in keypoints:
                keypoints[im.name] = pts.astype(np.float32)
                ids[im.name] = np.full((len(models), len(pts)), -1, np.int64)
            elif len(keypoints[im.name]) != len(pts):
                raise InputError(f"image {im.name}: {len(pts)} keypoints in reconstruction {m} "
                                 f"but {len(keypoints[im.name])} in another", field="model")
            ids[im.name][m] = p3d
    return keypoints, ids


def _write_keypoints(path: Path, keypoints: Mapping, ids: Mapping) -> None:
    import h5py
    with h5py.File(path, "w") as f:
        for name in sorted(keypoints):
            g = f.create_group(name)
            g.create_dataset("keypoints", data=keypoints[name])
            g.create_dataset("point3D_ids", data=ids[name])


def _write_features(path: Path, features: Mapping[str, Mapping], meta: dict) -> None:
    import h5py
    with h5py.File(path, "w") as f:
        f.attrs["meta"] = json.dumps(meta, sort_keys=True)
        for name in sorted(features):
            g = f.create_group(name)
            for key, value in features[name].items():
                g.create_dataset(key, data=np.asarray(value))


def _manifest_files(root: Path, reuse: Mapping[str, dict] | None = None) -> dict:
    """Every file's size and sha256; ``reuse``: entries known already (files linked to ones
    just checked), taken as they are when the size agrees."""
    files, reuse = {}, reuse or {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            rel = p.relative_to(root).as_posix()
            size = p.stat().st_size
            known = reuse.get(rel)
            files[rel] = dict(known) if known and known.get("bytes") == size else \
                {"bytes": size, "sha256": sha256_file(p)}
    return files


def _model_summary(m: int, rec) -> dict:
    images = [im.name for im in _registered(rec)]
    out = {"id": m, "n_images": len(images), "n_points3d": int(rec.num_points3D()),
           "images": images, "mean_reprojection_error_px": None, "mean_track_length": None}
    if rec.num_points3D():
        out["mean_reprojection_error_px"] = round(float(rec.compute_mean_reprojection_error()), 4)
        out["mean_track_length"] = round(float(rec.compute_mean_track_length()), 3)
    return out


def _local_features(names: Iterable[str], read, feature_conf: dict, pipeline, progress=False):
    """Each image's local features from the map's matcher (through the pipeline's cache:
    the build's matching already extracted them)."""
    from ..image_io import resize_longer
    from ..point_matchers import get_matcher
    pm = get_matcher(feature_conf["matcher"], feature_conf["matcher_conf"], device=pipeline.device,
                     cache=pipeline.cache)
    if not pm.per_image_features:
        raise ConfigError(f"matcher {feature_conf['matcher']!r} has no per-image features to "
                          "index; build or import the map with a sparse matcher "
                          "(aliked_lightglue, xfeat_lighterglue, xfeat, sift)", field="matcher")
    out = {}
    for name in names:
        feats = pm.features(resize_longer(read(name), feature_conf["size"])[0])
        out[name] = {k: np.asarray(v) for k, v in feats.items()}
    return out, pm


def _finish(staging: Path, models: Sequence, sources: Mapping[str, Path], settings: dict,
            conf: Mapping, pipeline, unregistered: Sequence[str] = ()) -> None:
    """Write a map into the empty folder ``staging``: images, models, keypoints, retrieval,
    features, manifest."""
    from ..image_io import read_image
    keypoints, ids = _model_keypoints(models)
    names = sorted(keypoints)
    for name in names:
        target = staging / "images" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(sources[name], target)
    for m, rec in enumerate(models):
        (staging / "models" / str(m)).mkdir(parents=True)
        rec.write(str(staging / "models" / str(m)))
    _write_keypoints(staging / "keypoints.h5", keypoints, ids)
    feature_conf = {k: settings[k] for k in ("matcher", "matcher_conf", "size")}
    feats, pm = _local_features(names, lambda n: read_image(staging / "images" / n,
                                                            field=f"image {n}"),
                                feature_conf, pipeline)
    meta = {**feature_conf, "matcher_conf": dict(pm.conf), "version": pm.features_version}
    index = RetrievalIndex.fit({n: f["descriptors"] for n, f in feats.items()}, meta,
                               conf["retrieval"])
    index.save(staging / "retrieval.npz")
    if conf["store_features"]:
        _write_features(staging / "features.h5", feats, meta)
    manifest = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "settings": {**settings, "matcher_conf": dict(pm.conf), "retrieval": index.conf},
        "images": names, "unregistered": sorted(unregistered),
        "models": [_model_summary(m, rec) for m, rec in enumerate(models)],
        "features": meta if conf["store_features"] else None,
        "files": _manifest_files(staging),
    }
    (staging / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")


def _claim(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a folder", field="out")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"--out: {out} exists and is not empty; pass --overwrite to replace "
                          "it, or choose another folder", field="out")


def _conf(conf) -> Mapping:
    conf = merge_conf(default_conf, conf, owner="map")
    from ..sfm import resolve_conf
    return {**conf, "sfm": resolve_conf(conf["preset"], **dict(conf["sfm"]))}


# ----------------------------------------------------------------------------- building

def build(images: str | os.PathLike, out: str | os.PathLike,
          cameras: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
          conf: Mapping | None = None, *, subset: str = "all",
          pairs: str | os.PathLike | None = None, sequential: int | None = None,
          retrieval_pairs: int | None = None, exhaustive: bool = False,
          work: str | os.PathLike | None = None, pipeline=None, overwrite: bool = False,
          progress: bool = True, engine: str = "local", address: str | None = None,
          workers: int | None = None) -> dict:
    """Build a map of the images of ``images`` (``subset``: all, even, odd) with a2pm's SfM
    (:func:`a2pm.sfm.match_pairs`, then pycolmap's incremental mapping keeping every
    reconstruction) and write it to ``out``.  Returns :func:`info` of the new map.

    ``cameras``: one or more ``cameras.jsonl`` files (K per image; a line's image path is
    relative to its file); without them COLMAP estimates the focal length.  Pairs: every
    pair (default), or the union of a ``pairs`` file's, ``sequential`` neighbours and each
    image's ``retrieval_pairs`` nearest images by the retrieval descriptor.  ``work``: keep the
    matching there (a second run resumes); by default a temporary folder, removed.
    ``engine``, ``address``, ``workers``: who matches (:func:`a2pm.sfm.match_pairs`).
    ``pipeline``: an :class:`a2pm.pipeline.Pipeline` with a cache (its cache then holds the
    database images' features, so localizing with the map's matcher extracts nothing)."""
    from ..sfm import pairs as pairs_step
    from ..sfm import reconstruction
    from ..atomic import atomic_path
    from ..sfm.match import check_options
    from ..sfm.run import match_pairs

    conf = _conf(conf)
    sfm_conf = conf["sfm"]
    check_options({k: sfm_conf[k] for k in ("area", "matcher", "size", "matcher_conf")})
    images, out = Path(images), Path(out)
    _claim(out, overwrite)
    names = select_subset(pairs_step.list_images(images), subset)
    if len(names) < 2:
        raise InputError(f"--images: {len(names)} image(s) in {images} ({subset}); a map needs "
                         "two at least", field="images")
    cams = read_camera_files(cameras, images, names) if cameras else None
    pipeline = _pipeline(pipeline)
    scratch = None
    if work is None:
        out.parent.mkdir(parents=True, exist_ok=True)
        scratch = work = tempfile.mkdtemp(prefix=f".tmp-{out.name}.work.", dir=out.parent)
    work = Path(work)
    try:
        src = work / "images"
        for name in names:  # the folder a2pm sfm reads: exactly the selected images
            target = src / name
            if not target.is_file() or target.stat().st_size != (images / name).stat().st_size:
                target.parent.mkdir(parents=True, exist_ok=True)
                _link_or_copy(images / name, target)
        cameras_file = None
        if cams:
            cameras_file = work / "cameras.jsonl"
            cameras_file.write_text("".join(json.dumps({
                "image": f"images/{n}", "width": c.width, "height": c.height,
                "K": np.asarray(c.K).tolist()}) + "\n" for n, c in cams.items()))
        pair_kw = {"pairs": pairs, "sequential": sequential, "retrieval": retrieval_pairs,
                   "exhaustive": exhaustive, "engine": engine, "address": address,
                   "workers": workers}
        mode = "+".join(m for m, v in (("file:" + Path(pairs).name if pairs else "", pairs),
                                       (f"sequential:{sequential}", sequential),
                                       (f"retrieval:{retrieval_pairs}", retrieval_pairs))
                        if v is not None) or "exhaustive"
        done = match_pairs(sfm_conf, src, work / "sfm", cameras=cameras_file, progress=progress,
                           pipeline=pipeline, retrieval_conf=conf["retrieval"], **pair_kw)
        models = reconstruction.map_database(sfm_conf["mapping"], work / "sfm", src,
                                             known_intrinsics=cams is not None)
        if not models:
            raise A2PMError(f"no reconstruction: no image of {images} was registered "
                            f"({done['verified_pairs']} of {done['n_pairs']} pairs verified)")
        registered = {im.name for rec in models for im in _registered(rec)}
        settings = {"source": "build", "area": sfm_conf["area"], "matcher": sfm_conf["matcher"],
                    "size": sfm_conf["size"], "matcher_conf": dict(sfm_conf["matcher_conf"]),
                    "grid_px": sfm_conf["grid_px"], "mapping": dict(sfm_conf["mapping"]),
                    "rotations": list(sfm_conf["rotations"]),
                    "estimator": sfm_conf["estimator"],
                    "estimator_threshold": sfm_conf["estimator_threshold"],
                    "pairs": mode, "subset": subset, "known_intrinsics": cams is not None,
                    "n_pairs": done["n_pairs"], "verified_pairs": done["verified_pairs"]}
        with atomic_path(out) as staging:
            staging.mkdir()
            _finish(staging, models, {n: src / n for n in registered}, settings, conf, pipeline,
                    unregistered=[n for n in names if n not in registered])
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
    return info(out)


def _link_or_copy(source: Path, target: Path) -> None:
    if target.exists():
        target.unlink()
    try:
        os.link(source.resolve(), target)
    except OSError:
        shutil.copyfile(source, target)


def _pipeline(pipeline):
    if pipeline is None:
        from ..cache import Cache
        from ..pipeline import Pipeline
        return Pipeline(cache=Cache())
    return pipeline


def read_camera_files(paths, images_dir: Path, names: Sequence[str]) -> dict:
    """Intrinsics (and ground truth when given) per name from one or more ``cameras.jsonl``
    files together; every name must be covered by one of them."""
    from ..sfm._io import read_camera_lines
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    by_path = {}
    for p in paths:
        by_path.update(read_camera_lines(p))
    root = Path(images_dir).resolve()
    out, missing = {}, []
    for n in names:
        cam = by_path.get((root / n).resolve())
        if cam is None:
            missing.append(n)
        else:
            out[n] = cam
    if missing:
        raise InputError(f"--cameras: no line for {len(missing)} image(s), e.g. {missing[0]!r}",
                         field="cameras")
    return out


# ----------------------------------------------------------------------------- importing

def _model_dirs(model: str | os.PathLike) -> list[Path]:
    root = Path(model)
    has = lambda p: any((p / f"cameras.{e}").is_file() for e in ("bin", "txt"))  # noqa: E731
    if has(root):
        return [root]
    subs = sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit() and has(p)),
                  key=lambda p: int(p.name)) if root.is_dir() else []
    if not subs:
        raise InputError(f"--model: no COLMAP model at {root} (cameras.bin or cameras.txt, or "
                         "numbered sub-folders holding one)", field="model")
    return subs


def import_model(model: str | os.PathLike | Sequence[str | os.PathLike],
                 images: str | os.PathLike, out: str | os.PathLike,
                 conf: Mapping | None = None, *, pipeline=None, overwrite: bool = False) -> dict:
    """A map from a model made by COLMAP or hloc (a folder with ``cameras``, ``images``,
    ``points3D`` .bin or .txt; a ``sparse/`` folder of numbered models; or several of
    them), whose image names are paths relative to ``images``.  The map's retrieval index
    and stored features are those of ``conf``'s matcher (``sfm`` overrides: matcher,
    matcher_conf, size).  Returns :func:`info` of the new map."""
    import pycolmap

    from ..atomic import atomic_path
    conf = _conf(conf)
    images, out = Path(images), Path(out)
    _claim(out, overwrite)
    if not images.is_dir():
        raise InputError(f"--images: no such folder: {images}", field="images")
    paths = [model] if isinstance(model, (str, os.PathLike)) else list(model)
    dirs = [d for p in paths for d in _model_dirs(p)]
    models = []
    for d in dirs:
        try:
            rec = pycolmap.Reconstruction(str(d))
        except Exception as exc:  # pycolmap raises its own error types for broken files
            raise InputError(f"--model: cannot read the model at {d}: {exc}",
                             field="model") from None
        if rec.num_reg_images() == 0:
            log.warning("model %s has no registered image; skipped", d)
            continue
        for im in _registered(rec):
            check_name(im.name, field="model")
            if not (images / im.name).is_file():
                raise InputError(f"--images: the model's image {im.name!r} is not in {images}",
                                 field="images")
        models.append(rec)
    if not models:
        raise InputError("--model: no registered image in the model(s)", field="model")
    models.sort(key=lambda r: -r.num_reg_images())
    sfm_conf = conf["sfm"]
    registered = {im.name for rec in models for im in _registered(rec)}
    settings = {"source": "import", "models": [str(Path(d).resolve()) for d in dirs],
                "matcher": sfm_conf["matcher"], "size": sfm_conf["size"],
                "matcher_conf": dict(sfm_conf["matcher_conf"])}
    pipeline = _pipeline(pipeline)
    with atomic_path(out) as staging:
        staging.mkdir()
        _finish(staging, models, {n: images / n for n in registered}, settings, conf, pipeline)
    return info(out)


# ----------------------------------------------------------------------------- reading

def _read_manifest(path: Path) -> dict:
    if not path.is_dir():
        raise _fault("not_a_map", f"unknown map: no folder {path}", field="map")
    try:
        manifest = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise _fault("not_a_map", f"unknown map: {path} holds no {MANIFEST}") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise _fault("not_a_map", f"map {path}: unreadable {MANIFEST} ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise _fault("not_a_map", f"map {path}: {MANIFEST} is not an {FORMAT} manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise _fault("not_a_map", f"map {path}: format version {manifest.get('version')!r}; "
                     f"this a2pm reads version {FORMAT_VERSION}")
    for key in ("images", "models", "files", "settings"):
        if key not in manifest:
            raise _fault("not_a_map", f"map {path}: {MANIFEST} has no {key!r}", field="map")
    if not isinstance(manifest["files"], dict):
        raise _fault("not_a_map", f"map {path}: {MANIFEST} 'files' is not a mapping", field="map")
    for name in list(manifest["files"]) + list(manifest["images"]):
        check_name(name)
    return manifest


def verify(path: str | os.PathLike, checksums: bool = True, exact: bool = False) -> dict:
    """Check a map folder against its manifest: every listed file there with its size and
    (``checksums``) sha256; with ``exact`` no file that the manifest does not list.
    Returns the manifest; raises :class:`~a2pm.errors.InputError` naming the first fault."""
    path = Path(path)
    manifest = _read_manifest(path)
    for rel, entry in manifest["files"].items():
        p = path / rel
        if not p.is_file() or p.is_symlink():
            raise _fault("checksum", f"map {path}: {rel} is missing", field="map")
        if p.stat().st_size != entry.get("bytes"):
            raise _fault("checksum", f"map {path}: {rel} is {p.stat().st_size} bytes, the manifest "
                             f"says {entry.get('bytes')}", field="map")
        if checksums and sha256_file(p) != entry.get("sha256"):
            raise _fault("checksum", f"map {path}: checksum of {rel} does not match the manifest",
                             field="map")
    for required in ["keypoints.h5", "retrieval.npz"] + [
            f"images/{n}" for n in manifest["images"]] + [
            f"models/{m['id']}/{f}" for m in manifest["models"] for f in ("cameras.bin",
                                                                            "images.bin",
                                                                            "points3D.bin")]:
        if required not in manifest["files"]:
            raise _fault("not_a_map", f"map {path}: the manifest lists no {required}", field="map")
    if exact:
        listed = set(manifest["files"]) | {MANIFEST}
        for p in path.rglob("*"):
            rel = p.relative_to(path).as_posix()
            if p.is_symlink() or (not p.is_dir() and rel not in listed):
                raise _fault("checksum", f"map {path}: {rel} is not in the manifest")
    return manifest


def info(path: str | os.PathLike) -> dict:
    """What a map holds (``a2pm map info``): ``path``, ``format_version``, ``created``,
    ``n_images``, ``n_models``, ``models`` (id, n_images, n_points3d, mean reprojection
    error, mean track length, images), ``unregistered``, ``settings``, ``retrieval``
    (n_clusters, dim, matcher, size), ``features`` (what the stored features are, or
    None), ``modified`` and ``history`` (each ``a2pm map extend``: time, images added,
    points added, reprojection error before and after) and ``bytes`` (all files)."""
    path = Path(path)
    m = _read_manifest(path)
    s = m["settings"]
    return {"path": str(path), "format_version": m["version"], "created": m.get("created"),
            "n_images": len(m["images"]), "n_models": len(m["models"]),
            "models": m["models"], "unregistered": m.get("unregistered", []), "settings": s,
            "retrieval": {**{k: s.get("retrieval", {}).get(k) for k in ("n_clusters", "dim")},
                          "matcher": s.get("matcher"), "size": s.get("size")},
            "features": m.get("features"), "modified": m.get("modified"),
            "history": m.get("extensions", []),
            "bytes": int(sum(f.get("bytes", 0) for f in m["files"].values()))}


class Map:
    """A loaded map: :meth:`load` reads a map folder.

    ``path``; ``manifest`` (``map.json``); ``settings`` (what it was built with: area,
    matcher, matcher_conf, size, ...); ``models`` (the :class:`pycolmap.Reconstruction` of
    each reconstruction, largest first); ``names`` (the database images, sorted);
    ``keypoints`` (name -> K x 2 float32) and ``point3D_ids`` (name -> n_models x K int64,
    -1 for none); ``index`` (:class:`~.retrieval.RetrievalIndex`).  Decoded images, the
    per-image lookup of 3D points and the covisibility are made on first use and kept.
    """

    def __init__(self, path: Path, manifest: dict, models: list, keypoints: dict,
                 point3D_ids: dict, index: RetrievalIndex):
        self.path, self.manifest, self.models = path, manifest, models
        self.settings = manifest["settings"]
        self.names = sorted(keypoints)
        self.keypoints, self.point3D_ids, self.index = keypoints, point3D_ids, index
        self._images: OrderedDict[str, np.ndarray] = OrderedDict()
        self._landmarks: dict[tuple[str, int], tuple] = {}
        self._points: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._covisibility: dict | None = None
        self._trees: dict[str, object] = {}
        self._added: dict[str, np.ndarray] = {}  # images grown into this Map, not yet written
        self._lock = threading.RLock()  # the caches below are shared by a service's threads
        self.warmed: set = set()  # what a2pm.localize has put into which cache already
        self._registered_in: dict[str, list[int]] = {n: [] for n in self.names}
        for m, rec in enumerate(models):
            for im in _registered(rec):
                self._registered_in.setdefault(im.name, []).append(m)

    @classmethod
    def load(cls, path: str | os.PathLike, verify_checksums: bool = True) -> "Map":
        """Read the map at ``path``, after checking it against its manifest (sizes always,
        sha256 with ``verify_checksums``).  An unknown or damaged map raises
        :class:`~a2pm.errors.InputError` with ``field="map"``."""
        import h5py
        import pycolmap
        path = Path(path)
        manifest = verify(path, checksums=verify_checksums)
        models = []
        for m in manifest["models"]:
            try:
                models.append(pycolmap.Reconstruction(str(path / "models" / str(m["id"]))))
            except Exception as exc:
                raise InputError(f"map {path}: cannot read reconstruction {m['id']} ({exc})",
                                 field="map") from None
        keypoints, ids = {}, {}
        try:
            with h5py.File(path / "keypoints.h5", "r") as f:
                for name in manifest["images"]:
                    keypoints[name] = np.asarray(f[name]["keypoints"], np.float32)
                    ids[name] = np.asarray(f[name]["point3D_ids"], np.int64)
        except (OSError, KeyError) as exc:
            raise InputError(f"map {path}: unreadable keypoints.h5 ({exc})") from None
        index = RetrievalIndex.load(path / "retrieval.npz")
        if sorted(index.names) != sorted(keypoints):
            raise InputError(f"map {path}: the retrieval index and the keypoints name different "
                             "images", field="map")
        return cls(path, manifest, models, keypoints, ids, index)

    def __repr__(self) -> str:
        return (f"Map({str(self.path)!r}, {len(self.names)} images, "
                f"{len(self.models)} reconstruction(s))")

    def info(self) -> dict:
        return info(self.path)

    def image_path(self, name: str) -> Path:
        return self.path / "images" / check_name(name)

    def image(self, name: str, keep: int = 32) -> np.ndarray:
        """A database image, decoded (the last ``keep`` are kept)."""
        from ..image_io import read_image
        with self._lock:
            if name in self._added:
                return self._added[name]
            if name in self._images:
                self._images.move_to_end(name)
                return self._images[name]
        image = read_image(self.image_path(name), field=f"map image {name}")
        with self._lock:
            self._images[name] = image
            while len(self._images) > keep:
                self._images.popitem(last=False)
        return image

    def models_of(self, name: str) -> list[int]:
        """The reconstructions in which database image ``name`` is registered."""
        return self._registered_in.get(name, [])

    def points3D(self, model: int) -> tuple[np.ndarray, np.ndarray]:
        """(sorted point ids, their xyz) of reconstruction ``model``."""
        with self._lock:
            if model not in self._points:
                rec = self.models[model]
                ids = np.array(sorted(rec.points3D), np.int64)
                xyz = np.array([rec.points3D[int(i)].xyz for i in ids],
                               np.float64).reshape(-1, 3)
                self._points[model] = (ids, xyz)
            return self._points[model]

    def landmarks(self, name: str, model: int):
        """Database image ``name``'s keypoints that have a 3D point in ``model``: a KD-tree
        over them (scipy), their point3D ids and their xyz."""
        key = (name, model)
        with self._lock:
            if key in self._landmarks:
                return self._landmarks[key]
            from scipy.spatial import cKDTree
            ids = self.point3D_ids[name][model]
            keep = ids >= 0
            pids, xyz_all = self.points3D(model)
            where = np.searchsorted(pids, ids[keep])
            entry = (cKDTree(self.keypoints[name][keep].astype(np.float64)), ids[keep],
                     xyz_all[where])
            self._landmarks[key] = entry
            return entry

    def keypoint_tree(self, name: str):
        """A KD-tree (scipy) over all of database image ``name``'s keypoints."""
        with self._lock:
            if name not in self._trees:
                from scipy.spatial import cKDTree
                self._trees[name] = cKDTree(self.keypoints[name].astype(np.float64))
            return self._trees[name]

    def grow(self, name: str, model: int, image: np.ndarray, descriptor: np.ndarray) -> None:
        """Take in an image just registered in reconstruction ``model`` (by
        :mod:`a2pm.localize.extend`, which changed ``models[model]`` in place): its keypoints
        and 3D points, the database keypoints that gained 3D points, its retrieval
        ``descriptor``; the decoded ``image`` is kept (the folder does not hold it yet)."""
        from .retrieval import RetrievalIndex
        rec = self.models[model]
        with self._lock:
            for im in _registered(rec):
                p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D],
                               np.int64)
                if im.name not in self.keypoints:
                    pts = np.array([p.xy for p in im.points2D], np.float64).reshape(-1, 2)
                    self.keypoints[im.name] = (pts - COLMAP_OFFSET).astype(np.float32)
                    self.point3D_ids[im.name] = np.full((len(self.models), len(pts)), -1,
                                                        np.int64)
                    self._registered_in[im.name] = [model]
                self.point3D_ids[im.name][model] = p3d
            self.names = sorted(self.keypoints)
            idx = self.index
            self.index = RetrievalIndex(
                list(idx.names) + [name],
                np.vstack([idx.descriptors, np.asarray(descriptor, np.float32)[None]]),
                idx.codebook, idx.features, idx.conf, idx.projection)
            self._added[name] = image
            self._landmarks = {k: v for k, v in self._landmarks.items() if k[1] != model}
            self._points.pop(model, None)
            self._trees.pop(name, None)
            self._covisibility = None

    def covisibility(self) -> dict[str, dict[str, int]]:
        """Per database image, the others it shares 3D points with, and how many."""
        with self._lock:
            if self._covisibility is None:
                tracks = []
                for rec in self.models:
                    for p in rec.points3D.values():
                        tracks.append([rec.images[e.image_id].name for e in p.track.elements])
                self._covisibility = covisibility_counts(tracks)
            return self._covisibility

    def stored_features(self, name: str) -> dict | None:
        """The features of ``name`` stored in the map (``manifest["features"]`` says whose),
        or None when the map stores none."""
        if not self.manifest.get("features") or not (self.path / "features.h5").is_file():
            return None
        import h5py
        with h5py.File(self.path / "features.h5", "r") as f:
            if name not in f:
                return None
            return {k: np.asarray(v) for k, v in f[name].items()}
