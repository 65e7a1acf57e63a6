"""Step 2: match every pair, on the local pipeline or through a running service.

Each finished pair is stored at once (``OUT_DIR/pairs/``, one file per pair,
written atomically): a run that is killed loses only the pairs in flight, and
the same command run again skips the pairs already there.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ..config import merge_conf
from ..errors import ConfigError, InputError
from ..geometry import fundamental_from_pose
from ._io import Camera, PairRecord, PairStore

__all__ = ["image_size", "record_from_pipeline", "record_from_client", "match_local",
           "match_remote", "ImageReader", "check_options", "service_options", "check_rotations",
           "rotate_image", "unrotate_points", "parse_rotations", "progress_bar"]

log = logging.getLogger(__name__)


def image_size(path: Path, name: str) -> tuple[int, int]:
    """(width, height) of an image file after its EXIF orientation, from its header."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(path) as im:
            w, h = im.size
            orientation = im.getexif().get(0x0112, 1)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise InputError(f"image {name}: cannot read {path} ({exc})", field="images") from None
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


class ImageReader:
    """Decoded images by name, the last ``keep`` kept (a pair list revisits its images)."""

    def __init__(self, images_dir: Path, keep: int = 16):
        self.dir, self.keep = Path(images_dir), keep
        self._images: OrderedDict[str, np.ndarray] = OrderedDict()

    def __call__(self, name: str) -> np.ndarray:
        from ..image_io import read_image
        if name in self._images:
            self._images.move_to_end(name)
            return self._images[name]
        image = read_image(self.dir / name, field=f"image {name}")
        self._images[name] = image
        while len(self._images) > self.keep:
            self._images.popitem(last=False)
        return image


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)


def _record(name0, name1, points0, points1, confidence, R, t, F, inliers, cam0, cam1) -> PairRecord:
    n = len(points0)
    if inliers is None or (R is None and F is None):
        return PairRecord(name0, name1, points0, points1, confidence, np.zeros(n, bool))
    inliers = np.asarray(inliers, dtype=bool).reshape(-1)
    if R is not None:
        R, t = np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3)
        F = fundamental_from_pose(R, t, cam0.K, cam1.K)
        return PairRecord(name0, name1, points0, points1, confidence, inliers, "E",
                          F=F / np.abs(F).max(), E=_skew(t) @ R, R=R, t=t)
    return PairRecord(name0, name1, points0, points1, confidence, inliers, "F",
                      F=np.asarray(F, np.float64))


def record_from_pipeline(name0: str, name1: str, r, cam0: Camera | None,
                         cam1: Camera | None) -> PairRecord:
    """A :class:`a2pm.pipeline.MatchResult` as a stored pair."""
    m = r.matches
    if cam0 is not None:
        pose = r.pose
        return _record(name0, name1, m.points0, m.points1, m.confidence,
                       None if pose is None else pose.R, None if pose is None else pose.t, None,
                       None if pose is None else pose.inliers, cam0, cam1)
    return _record(name0, name1, m.points0, m.points1, m.confidence, None, None, r.F,
                   r.F_inliers, cam0, cam1)


def record_from_client(name0: str, name1: str, r, cam0: Camera | None,
                       cam1: Camera | None) -> PairRecord:
    """An :class:`a2pm_client.MatchResult` (the service's answer) as a stored pair."""
    p = r.pose
    essential = p.model == "essential" and cam0 is not None
    return _record(name0, name1, r.points0, r.points1, r.confidence,
                   p.R if essential else None, p.t if essential else None,
                   None if essential else p.F, p.inliers, cam0, cam1)


def check_rotations(rotations, min_inliers: int) -> tuple[int, ...]:
    """``rotations`` as a tuple of in-plane angles (degrees, counter-clockwise): 0, 90, 180 or
    270, each once, 0 first (upright pairs are never matched rotated when upright works)."""
    if isinstance(rotations, (int, str)) or not hasattr(rotations, "__iter__"):
        raise ConfigError(f"rotations must be a list of angles among 0, 90, 180, 270, got "
                          f"{rotations!r}", field="rotations")
    out = tuple(rotations)
    if not out or out[0] != 0 or len(set(out)) != len(out) or \
            any(isinstance(a, bool) or a not in (0, 90, 180, 270) for a in out):
        raise ConfigError(f"rotations must start with 0 and hold each of 0, 90, 180, 270 at "
                          f"most once, got {list(out)!r}", field="rotations")
    if not isinstance(min_inliers, int) or isinstance(min_inliers, bool) or min_inliers < 1:
        raise ConfigError(f"rotation_min_inliers must be a whole number >= 1, got "
                          f"{min_inliers!r}", field="rotation_min_inliers")
    return out


def parse_rotations(text: str | None) -> list[int] | None:
    """``--rotations 0,180`` as a list (None: not given); checked by :func:`check_rotations`."""
    if text is None:
        return None
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"--rotations: expected angles separated by commas, e.g. 0,180, got "
                         f"{text!r}", field="rotations") from None
    check_rotations(out, 1)
    return out


def rotate_image(image: np.ndarray, angle: int) -> np.ndarray:
    """``image`` turned ``angle`` degrees counter-clockwise (np.rot90)."""
    return np.ascontiguousarray(np.rot90(image, angle // 90))


def unrotate_points(points: np.ndarray, angle: int, width: int, height: int) -> np.ndarray:
    """Pixels of :func:`rotate_image`'s output back to the ``width`` x ``height`` original."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    x, y = p[:, 0], p[:, 1]
    if angle == 0:
        return p.copy()
    if angle == 90:    # rot90 once: (x, y) -> (y, W - 1 - x)
        return np.column_stack([width - 1 - y, x])
    if angle == 180:
        return np.column_stack([width - 1 - x, height - 1 - y])
    return np.column_stack([y, height - 1 - x])  # 270: (x, y) -> (H - 1 - y, x)


def _inliers(r, essential: bool) -> int:
    mask = (r.pose.inliers if r.pose is not None else None) if essential else r.F_inliers
    return 0 if mask is None else int(np.count_nonzero(mask))


def match_rotated(pipeline, image0, image1, K0, K1, options: Mapping,
                  rotations: Sequence[int] = (0,), min_inliers: int = 15):
    """Match a pair as :meth:`Pipeline.match` does; with more ``rotations`` than 0, a pair
    with fewer than ``min_inliers`` verified matches upright is matched again with image 1
    turned by each angle in turn (until one reaches ``min_inliers``), and the turn with the
    most verified matches is kept, its points put back into image 1's own pixels and its
    geometry estimated there again (E with the given K, else F).  Returns
    ``(MatchResult, angle)``.  For image sets taken at several camera rolls (a ring over an
    object, a camera turned on its side) with a matcher that is not rotation invariant."""
    import dataclasses

    from ..pipeline import _MatchOptions, _pose_or_fundamental
    essential = K0 is not None
    best, best_angle, best_n = None, 0, -1
    for angle in rotations:
        if angle == 0:
            r = pipeline.match(image0, image1, K0=K0, K1=K1, **options)
        else:
            r = pipeline.match(image0, rotate_image(image1, angle), **options)
            h, w = image1.shape[:2]
            m = r.matches
            m = dataclasses.replace(m, points1=unrotate_points(m.points1, angle, w, h))
            opts = _MatchOptions(area=options.get("area", "none"),
                                 matcher=options.get("matcher"), size=options["size"],
                                 max_matches=None,
                                 estimator=options.get("estimator") or pipeline.conf["estimator"],
                                 estimator_threshold=options.get("estimator_threshold"))
            pose, F, F_inl = _pose_or_fundamental(m, image0.shape, image1.shape, K0, K1, opts)
            r = dataclasses.replace(r, matches=m, pose=pose, F=F,
                                    F_inliers=None if F_inl is None else np.asarray(F_inl, bool))
        n = _inliers(r, essential)
        if n > best_n:
            best, best_angle, best_n = r, angle, n
        if n >= min_inliers:
            break
    return best, best_angle


def progress_bar(total: int, enabled: bool, desc: str, unit: str = "pair"):
    """A tqdm bar (done / total, per second, ETA) on stderr; a context manager."""
    from tqdm.auto import tqdm
    return tqdm(total=total, unit=unit, desc=desc, disable=not enabled, smoothing=0.1,
                dynamic_ncols=True)


def match_local(pipeline, images_dir: Path, todo: Sequence[tuple[str, str]], store: PairStore,
                cameras: Mapping[str, Camera] | None, options: Mapping, progress: bool = True,
                on_pair: Callable[[PairRecord], None] | None = None,
                rotations: Sequence[int] = (0,), rotation_min_inliers: int = 15,
                read: ImageReader | None = None) -> int:
    """Match ``todo`` one pair after the other with ``pipeline`` (its models use every core);
    ``rotations``: see :func:`match_rotated`."""
    read = read or ImageReader(images_dir)
    with progress_bar(len(todo), progress, "a2pm: pairs") as bar:
        for a, b in todo:
            c0 = cameras[a] if cameras else None
            c1 = cameras[b] if cameras else None
            r, angle = match_rotated(pipeline, read(a), read(b), None if c0 is None else c0.K,
                                     None if c1 is None else c1.K, options, rotations,
                                     rotation_min_inliers)
            if angle:
                log.info("%s %s matched with %s turned %d deg", a, b, b, angle)
            rec = record_from_pipeline(a, b, r, c0, c1)
            store.write(rec)
            if on_pair is not None:
                on_pair(rec)
            bar.update(1)
    return len(todo)


def match_remote(server: str, images_dir: Path, todo: Sequence[tuple[str, str]],
                 store: PairStore, cameras: Mapping[str, Camera] | None, options: Mapping,
                 workers: int = 4, progress: bool = True, api_key: str | None = None) -> int:
    """Match ``todo`` through the service at ``server`` (the SDK's ``match_pairs``), up to
    ``workers`` requests in flight; each answer is stored as it arrives."""
    from a2pm_client import A2PMClientError, Client
    intrinsics = {n: c.K for n, c in cameras.items()} if cameras else None

    def keep(name0, name1, result):
        store.write(record_from_client(name0, name1, result, cameras[name0] if cameras else None,
                                       cameras[name1] if cameras else None))
    try:
        with Client(server, api_key=api_key) as client:
            client.match_pairs(images_dir, todo, intrinsics=intrinsics, on_result=keep,
                               concurrency=workers, progress=progress,
                               **service_options(options))
    except A2PMClientError as exc:
        from ..errors import A2PMError
        raise A2PMError(f"--server {server}: {exc}") from None
    return len(todo)


def check_options(options: Mapping) -> None:
    """The matching options, checked before anything is written."""
    from ..area_matchers import available_area_matchers
    from ..point_matchers import available_matchers
    if options["area"] not in available_area_matchers():
        raise ConfigError(f"unknown area method {options['area']!r}; allowed: "
                          f"{', '.join(available_area_matchers())}", field="area")
    if options["matcher"] not in available_matchers():
        raise ConfigError(f"unknown matcher {options['matcher']!r}; allowed: "
                          f"{', '.join(available_matchers())}", field="matcher")
    size = options["size"]
    if not isinstance(size, int) or isinstance(size, bool) or not 32 <= size <= 4096:
        raise ConfigError(f"size must be a whole number of pixels in 32..4096, got {size!r}",
                          field="size")
    from ..point_matchers import MATCHERS
    merge_conf(MATCHERS[options["matcher"]].default_conf, options["matcher_conf"],
               owner=f"matcher '{options['matcher']}'")


def service_options(options: Mapping) -> dict:
    """The matching options as the service takes them (of matcher_conf: max_keypoints)."""
    extra = dict(options["matcher_conf"])
    out = {k: options[k] for k in ("area", "matcher", "size")}
    if "max_keypoints" in extra:
        out["max_keypoints"] = extra.pop("max_keypoints")
    if extra:
        raise ConfigError(f"with --server, matcher_conf may set max_keypoints only, not "
                          f"{', '.join(sorted(extra))}", field="matcher_conf")
    return out

