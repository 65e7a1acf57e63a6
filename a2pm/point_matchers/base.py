"""The point-matcher interface: two images in, matched keypoints out."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import torch

from ..cache import NullCache, content_key
from ..config import merge_conf
from ..device import resolve_device
from ..image_io import check_image
from ..parallel import both

__all__ = ["Matches", "PointMatcher", "feature_tensor", "image_to_tensor", "pad_to",
           "PAIR_MATCHES_VERSION"]

#: bump when ``match_features``' output changes for the same features, so cached pair
#: matches of older code are not reused (a ``features_version`` bump renews them too)
PAIR_MATCHES_VERSION = "1"


@dataclass(frozen=True)
class Matches:
    """Point matches between two images.

    ``points0`` and ``points1`` are ``N x 2`` float64 arrays of (x, y) pixel
    coordinates in the images as they were given to the matcher (x right,
    y down, the centre of the top-left pixel at (0, 0)); ``confidence`` is an
    ``N`` float64 array in [0, 1], higher is better.
    """

    points0: np.ndarray
    points1: np.ndarray
    confidence: np.ndarray

    def __post_init__(self):
        for name in ("points0", "points1"):
            arr = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 2)
            object.__setattr__(self, name, arr)
        conf = np.asarray(self.confidence, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "confidence", conf)
        if not (len(self.points0) == len(self.points1) == len(conf)):
            raise ValueError("points0, points1 and confidence must have the same length")

    def __len__(self) -> int:
        return len(self.points0)

    @classmethod
    def empty(cls) -> "Matches":
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def select(self, mask_or_index: np.ndarray) -> "Matches":
        return Matches(self.points0[mask_or_index], self.points1[mask_or_index],
                       self.confidence[mask_or_index])

    def transformed(self, scale0=(1.0, 1.0), offset0=(0.0, 0.0),
                    scale1=(1.0, 1.0), offset1=(0.0, 0.0)) -> "Matches":
        """Map coordinates with ``p' = p * scale + offset`` per image."""
        return Matches(self.points0 * np.asarray(scale0) + np.asarray(offset0),
                       self.points1 * np.asarray(scale1) + np.asarray(offset1),
                       self.confidence)

    def inside(self, shape0, shape1) -> "Matches":
        """Only the matches whose points lie on their images (sub-pixel refinement may overshoot)."""
        def ok(p, shape):
            h, w = shape[:2]
            return (p[:, 0] >= -0.5) & (p[:, 0] <= w - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= h - 0.5)
        keep = ok(self.points0, shape0) & ok(self.points1, shape1)
        return self if keep.all() else self.select(keep)

    def as_dict(self) -> dict[str, np.ndarray]:
        """The three arrays by name (what the cache keeps of a pair's matches)."""
        return {"points0": self.points0, "points1": self.points1, "confidence": self.confidence}

    @classmethod
    def from_dict(cls, d: Mapping[str, np.ndarray]) -> "Matches":
        return cls(d["points0"], d["points1"], d["confidence"])

    def top(self, n: int | None) -> "Matches":
        """The ``n`` most confident matches (all of them when ``n`` is None)."""
        if n is None or len(self) <= n:
            return self
        order = np.argsort(-self.confidence, kind="stable")[:n]
        return self.select(np.sort(order))


class PointMatcher:
    """Base class of the point-matcher adapters.

    Subclasses set ``name``, ``default_conf`` and implement ``_match``, or, for a
    sparse matcher whose keypoints and descriptors are a per-image product,
    ``extract`` (one image -> a dict of numpy arrays) and ``match_features`` (two
    such dicts -> matches).  The configuration is merged once at construction and
    never mutated.  Models are loaded through :mod:`a2pm.point_matchers._models`,
    once per process.

    ``cache``: an :class:`a2pm.cache.Cache`; a sparse matcher then keeps each
    image's features in it by content (key: the image's pixels, the matcher's name
    and conf, ``features_version``), so N pairs over M images cost M extractions
    and N ``match_features`` calls, and each pair's matches (key: both images' feature
    keys in order, the conf, ``features_version`` and :data:`PAIR_MATCHES_VERSION`), so a
    pair matched again costs no ``match_features`` call.  ``feature_stats`` counts
    extractions, feature hits and pair hits.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[Mapping[str, Any]] = {}
    #: whether ``match_batch`` runs a batch through the network at once
    batched: ClassVar[bool] = False
    #: the shortest side (px) the adapter's network takes; :meth:`match` pads shorter images
    min_side: ClassVar[int] = 1
    #: bump when ``extract``'s output changes, so cached features of older code are not reused
    features_version: ClassVar[str] = "1"
    #: whether the pair step's cost grows with the square of ``max_keypoints`` (LightGlue's
    #: attention): the fusion then gives area crops a smaller budget (``crop_keypoints``)
    quadratic_in_keypoints: ClassVar[bool] = False
    #: how the fusion's area crops get their features with ``crop_features="auto"``:
    #: "extract" (each crop a new image) or "shared" (the keypoints of the image's own
    #: features inside the crop, a2pm.fusion.shared)
    crop_features: ClassVar[str] = "extract"
    #: the segmenter's preset for this matcher's areas on the CPU when the caller names none
    #: (None: the segmenter's own CPU default, "fast"); measured per matcher (issue 36)
    cpu_segmenter_preset: ClassVar[str | None] = None

    def __init__(self, conf: Mapping[str, Any] | None = None, device: str | torch.device = "auto",
                 cache=None):
        self.conf = merge_conf(self.default_conf, conf, owner=f"matcher '{self.name}'")
        self.device = resolve_device(device)
        self.cache = cache if cache is not None else NullCache()
        self.feature_stats = {"extractions": 0, "hits": 0, "pair_hits": 0}
        self._variants: dict[tuple, "PointMatcher"] = {}

    @property
    def per_image_features(self) -> bool:
        """Whether this matcher splits into ``extract`` per image and ``match_features`` per pair."""
        return type(self).extract is not PointMatcher.extract

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match two uint8 images (HxW gray or HxWx3 RGB), of any size from 1 x 1 up; an
        image with a side under :attr:`min_side` is matched padded (:func:`pad_to`)."""
        image0 = check_image(image0, "image0")
        image1 = check_image(image1, "image1")
        if self.per_image_features:
            return self._match_per_image([(image0, image1)])[0]
        with torch.inference_mode():
            m = self._match(pad_to(image0, self.min_side), pad_to(image1, self.min_side))
        return m.inside(image0.shape, image1.shape)

    def _match_per_image(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Matches]:
        """Pairs of checked images: the first images' features are extracted while the
        second images' are (:func:`a2pm.parallel.both`, each on half of torch's threads),
        then each pair's are matched.  Measured on 2 vCPUs, four 640 x 490 crops: XFeat
        0.43 -> 0.29 s, ALIKED 3.27 -> 2.31 s against one after the other on both threads
        (the convolutions and keypoint sampling of one image do not keep two cores busy)."""
        if not self.cache.enabled:
            feats0, feats1 = both(lambda: [self.features(a) for a, _ in pairs],
                                  lambda: [self.features(b) for _, b in pairs])
            with torch.inference_mode():
                return [self.match_features(f0, f1).inside(a.shape, b.shape)
                        for (a, b), f0, f1 in zip(pairs, feats0, feats1)]
        # with a cache, a pair matched before is answered from it (its features not even
        # read); the others' features come from (or go to) the cache, then are matched
        keys = both(lambda: [self._feature_key(pad_to(a, self.min_side)) for a, _ in pairs],
                    lambda: [self._feature_key(pad_to(b, self.min_side)) for _, b in pairs])
        pair_keys = [self.pair_key(k0, k1) for k0, k1 in zip(*keys)]
        found = [self.cache.get(key) for key in pair_keys]
        todo = [i for i, got in enumerate(found) if got is None]
        self.feature_stats["pair_hits"] += len(pairs) - len(todo)
        feats0, feats1 = both(
            lambda: [self.features(pairs[i][0], keys[0][i]) for i in todo],
            lambda: [self.features(pairs[i][1], keys[1][i]) for i in todo])
        with torch.inference_mode():
            for i, f0, f1 in zip(todo, feats0, feats1):
                found[i] = self.cache.set(pair_keys[i], self.match_features(f0, f1).as_dict())
        return [Matches.from_dict(m).inside(a.shape, b.shape) for (a, b), m in zip(pairs, found)]

    def pair_key(self, key0: str, key1: str, parts=()) -> str:
        """The cache key of the matches between the features of keys ``key0`` and ``key1`` (in
        that order) with this matcher's conf; ``parts``: what else selects them (JSON
        values, e.g. the windows of two area crops taken from those features)."""
        return content_key(json.dumps([key0, key1, *parts]).encode(),
                           f"pair_matches/{self.name}", dict(self.conf),
                           f"{self.features_version}.{PAIR_MATCHES_VERSION}")

    def features(self, image: np.ndarray, key: str | None = None) -> dict:
        """``extract(image)``, from the cache when it holds this image's features (an image
        with a side under :attr:`min_side` is extracted padded, :func:`pad_to`); ``key``:
        its :meth:`feature_key` when the caller has it already."""
        image = pad_to(check_image(image, "image"), self.min_side)
        if not self.cache.enabled:
            self.feature_stats["extractions"] += 1
            with torch.inference_mode():
                return self.extract(image)
        key = key or self._feature_key(image)

        def compute():
            with torch.inference_mode():
                return self.extract(image)
        value, hit = self.cache.get_or_compute(key, compute)
        self.feature_stats["hits" if hit else "extractions"] += 1
        return value

    def feature_key(self, image: np.ndarray) -> str:
        """The cache key under which :meth:`features` keeps ``image``'s features (a caller
        holding them, e.g. a localization map, can put them there with ``cache.set``)."""
        return self._feature_key(pad_to(check_image(image, "image"), self.min_side))

    def _feature_key(self, padded: np.ndarray) -> str:
        return content_key(padded, f"features/{self.name}", dict(self.conf), self.features_version)

    def prepare(self, image: np.ndarray) -> dict[str, bool]:
        """Put ``image``'s features into the cache now; ``{"features": hit}`` (``{}`` for a
        matcher without per-image features or without a cache)."""
        if not (self.per_image_features and self.cache.enabled):
            return {}
        before = self.feature_stats["hits"]
        self.features(image)
        return {"features": self.feature_stats["hits"] > before}

    def variant(self, **changes) -> "PointMatcher":
        """This matcher with some settings changed (e.g. ``max_keypoints``): same device and
        cache (the cache keys carry the conf), the models shared; made once per change."""
        key = tuple(sorted(changes.items()))
        if not key:
            return self
        if key not in self._variants:
            self._variants[key] = type(self)({**dict(self.conf), **changes}, self.device, self.cache)
        return self._variants[key]

    def extract(self, image: np.ndarray) -> dict:
        """Keypoints (``keypoints``: N x 2 float32 pixels) and descriptors of one image."""
        raise NotImplementedError

    def match_features(self, feats0: Mapping[str, np.ndarray],
                       feats1: Mapping[str, np.ndarray]) -> Matches:
        """Matches between two images' ``extract`` outputs."""
        raise NotImplementedError

    def match_batch(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Matches]:
        """Match several pairs (with per-image features, the two sides' features extracted
        at once, :meth:`_match_per_image`); adapters that accept batches override this."""
        if not self.per_image_features:
            return [self.match(a, b) for a, b in pairs]
        return self._match_per_image([(check_image(a, "image0"), check_image(b, "image1"))
                                      for a, b in pairs])

    def _match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"name": self.name, "conf": dict(self.conf), "device": str(self.device)}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({dict(self.conf)})"


def feature_tensor(feats: Mapping[str, np.ndarray], key: str, device) -> torch.Tensor:
    """One array of an ``extract`` output as a tensor on ``device`` (a copy: cached arrays
    are read-only)."""
    return torch.tensor(np.asarray(feats[key]), device=device)


def pad_to(image: np.ndarray, min_side: int) -> np.ndarray:
    """``image`` with black rows and columns added at the bottom and right until each side
    is at least ``min_side`` (pixel coordinates unchanged); ``image`` itself when it is."""
    h, w = image.shape[:2]
    if h >= min_side and w >= min_side:
        return image
    out = np.zeros((max(h, min_side), max(w, min_side)) + image.shape[2:], dtype=image.dtype)
    out[:h, :w] = image
    return out


def image_to_tensor(image: np.ndarray, device: torch.device, gray: bool = False) -> torch.Tensor:
    """uint8 HxW / HxWx3 -> float 1xCxHxW in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    t = t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]
    t = t.float() / 255.0
    if gray and t.shape[1] == 3:
        t = t.mean(dim=1, keepdim=True)
    return t
