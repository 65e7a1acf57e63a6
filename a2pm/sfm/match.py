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
           "match_remote", "ImageReader", "check_options", "service_options"]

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


def _bar(total: int, enabled: bool, desc: str):
    from tqdm.auto import tqdm
    return tqdm(total=total, unit="pair", desc=desc, disable=not enabled, smoothing=0.1,
                dynamic_ncols=True)


def match_local(pipeline, images_dir: Path, todo: Sequence[tuple[str, str]], store: PairStore,
                cameras: Mapping[str, Camera] | None, options: Mapping, progress: bool = True,
                on_pair: Callable[[PairRecord], None] | None = None) -> int:
    """Match ``todo`` one pair after the other with ``pipeline`` (its models use every core)."""
    read = ImageReader(images_dir)
    bar = _bar(len(todo), progress, "a2pm match-pairs")
    try:
        for a, b in todo:
            c0 = cameras[a] if cameras else None
            c1 = cameras[b] if cameras else None
            r = pipeline.match(read(a), read(b), K0=None if c0 is None else c0.K,
                               K1=None if c1 is None else c1.K, **options)
            rec = record_from_pipeline(a, b, r, c0, c1)
            store.write(rec)
            if on_pair is not None:
                on_pair(rec)
            bar.update(1)
    finally:
        bar.close()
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

