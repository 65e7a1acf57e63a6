"""Typed answers of the service, with numpy arrays.

Coordinates are pixels of the images as sent (EXIF orientation applied), x right,
y down, the centre of the top-left pixel at (0, 0).  Times are seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["ImageRef", "Area", "Pose", "MatchResult", "MapInfo", "LocalizeResult"]


@dataclass(frozen=True)
class ImageRef:
    """An uploaded image: pass it to ``match`` instead of the file."""

    id: str
    width: int
    height: int
    channels: int = 3
    cache_hits: dict = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: dict) -> "ImageRef":
        return cls(d["id"], int(d["width"]), int(d["height"]), int(d.get("channels", 3)),
                   dict(d.get("cache_hits", {})))


@dataclass(frozen=True)
class Area:
    """One point-matched area pair: boxes ``[x0, y0, x1, y1]`` in each image's pixels."""

    box0: np.ndarray
    box1: np.ndarray
    matches: int
    inliers: int
    kept: bool
    status: str
    score: Optional[float] = None
    mean_sampson: Optional[float] = None
    consistency: Optional[float] = None


@dataclass(frozen=True)
class ScreenedOut:
    """An area pair the fusion's support screen dropped before point matching."""

    box0: np.ndarray
    box1: np.ndarray
    score: Optional[float]
    direction: str


@dataclass(frozen=True)
class Pose:
    """``model`` "essential": ``R`` (3x3), ``t`` (3, unit), X1 = R X0 + t; "fundamental": ``F``.
    ``inliers``: boolean mask over the matches (None when no model was found)."""

    model: str
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    F: Optional[np.ndarray]
    inliers: Optional[np.ndarray]

    @property
    def n_inliers(self) -> int:
        return 0 if self.inliers is None else int(self.inliers.sum())


@dataclass(frozen=True)
class MatchResult:
    """``points0``/``points1``: N x 2 float64 pixels; ``confidence``: N in [0, 1].
    ``area_used``: the area method that ran (``none``, ``dmesa``, ``mesa``; with
    ``area="auto"`` the service's choice); ``auto_reason``: for ``auto``, the figures of the
    whole-image match, the thresholds and which were weak (else None)."""

    points0: np.ndarray
    points1: np.ndarray
    confidence: np.ndarray
    areas: tuple
    pose: Pose
    image0: ImageRef
    image1: ImageRef
    fallback_used: bool = False
    n_area_pairs: int = 0
    timings: dict = field(default_factory=dict)
    cache_hits: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict, repr=False)
    area_used: str = "none"
    auto_reason: Optional[dict] = None
    screened_out: tuple = ()

    def __len__(self) -> int:
        return len(self.points0)

    @classmethod
    def from_json(cls, d: dict) -> "MatchResult":
        m = d["matches"]

        def pts(x):
            return np.asarray(x, dtype=np.float64).reshape(-1, 2)

        def mat(x, shape):
            return None if x is None else np.asarray(x, dtype=np.float64).reshape(shape)
        p = d["pose"]
        pose = Pose(p["model"], mat(p.get("R"), (3, 3)), mat(p.get("t"), (3,)), mat(p.get("F"), (3, 3)),
                    None if p.get("inlier_mask") is None else np.asarray(p["inlier_mask"], dtype=bool))
        areas = tuple(Area(np.asarray(a["box0"], float), np.asarray(a["box1"], float), int(a["matches"]),
                           int(a["inliers"]), bool(a["kept"]), a["status"], a.get("score"),
                           a.get("mean_sampson"), a.get("consistency")) for a in d.get("areas", ()))
        return cls(pts(m["points0"]), pts(m["points1"]), np.asarray(m["confidence"], dtype=np.float64),
                   areas, pose, ImageRef.from_json(d["image0"]), ImageRef.from_json(d["image1"]),
                   bool(d.get("fallback_used")), int(d.get("n_area_pairs", 0)), dict(d.get("timings", {})),
                   dict(d.get("cache_hits", {})), dict(d.get("settings", {})), dict(d.get("versions", {})), d,
                   area_used=d.get("area_used", "none"), auto_reason=d.get("auto_reason"),
                   screened_out=tuple(ScreenedOut(np.asarray(s["box0"], float),
                                                  np.asarray(s["box1"], float), s.get("score"),
                                                  s["direction"])
                                      for s in d.get("screened_out", ())))


@dataclass(frozen=True)
class MapInfo:
    """A map of the service (``GET /v1/maps``): ``id``, ``checksum`` (sha256 of its map.json),
    ``images`` (database images), ``reconstructions``, ``matcher``, ``size``, ``settings``,
    ``version`` (the one served) and, from ``get_map`` and ``rollback_map``, ``history``: the
    versions kept, oldest first (dicts: version, checksum, created, source, images,
    images_added)."""

    id: str
    checksum: str
    images: int
    reconstructions: tuple = ()
    matcher: Optional[str] = None
    size: Optional[int] = None
    settings: dict = field(default_factory=dict)
    created: Optional[str] = None
    bytes: int = 0
    replaced: Optional[bool] = None  # upload_map: a map with this id was replaced
    version: int = 1
    history: Optional[tuple] = None

    @classmethod
    def from_json(cls, d: dict) -> "MapInfo":
        history = d.get("history")
        return cls(d["id"], d["checksum"], int(d["images"]), tuple(d.get("reconstructions", ())),
                   d.get("matcher"), d.get("size"), dict(d.get("settings") or {}),
                   d.get("created"), int(d.get("bytes", 0)), d.get("replaced"),
                   int(d.get("version", 1)), None if history is None else tuple(history))


@dataclass(frozen=True)
class MapExtension:
    """``POST /v1/maps/{id}/images``'s answer: ``map`` (the map now: its new ``version`` when
    ``extended``), ``added`` (per image: name, model, inliers, observations, points_added,
    reprojection_error_px before / after, ...), ``refused`` (per image: name, ``reason``
    duplicate / name_taken / not_localized, message), ``points_added``,
    ``reprojection_error_px`` (the reconstructions' mean, before / after), ``seconds``."""

    map: MapInfo
    added: tuple
    refused: tuple
    points_added: int
    reprojection_error_px: dict
    extended: bool
    seconds: float

    @property
    def added_names(self) -> list[str]:
        return [a["name"] for a in self.added]

    @classmethod
    def from_json(cls, d: dict) -> "MapExtension":
        return cls(MapInfo.from_json(d), tuple(d.get("added") or ()),
                   tuple(d.get("refused") or ()), int(d.get("points_added", 0)),
                   dict(d.get("reprojection_error_px") or {}), bool(d.get("extended")),
                   float(d.get("seconds", 0.0)))


@dataclass(frozen=True)
class LocalizeResult:
    """``POST /v1/localize``'s answer.  ``localized``: whether a pose was found (else
    ``reason`` says why, and ``R``, ``t``, ``qvec`` are None).  ``R`` (3x3), ``t`` (3):
    x_cam = R X + t, X in the map's frame; ``qvec``: R as (w, x, y, z); ``inliers``: the
    pose's inlier 2D-3D correspondences; ``K``: the intrinsics used; ``intrinsics_source``:
    request, exif or inferred."""

    localized: bool
    reason: Optional[str]
    R: Optional[np.ndarray]
    t: Optional[np.ndarray]
    qvec: Optional[np.ndarray]
    inliers: int
    n_correspondences: int
    model: Optional[int]
    K: np.ndarray
    intrinsics_source: str
    map: str
    checksum: str
    db_images: tuple = ()
    retrieved: tuple = ()
    timings: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def center(self) -> Optional[np.ndarray]:
        """The camera centre in the map's frame (-R^T t), or None."""
        return None if self.R is None else -self.R.T @ self.t

    @classmethod
    def from_json(cls, d: dict) -> "LocalizeResult":
        pose = d.get("cam_from_world") or {}

        def arr(key, shape):
            return None if pose.get(key) is None else \
                np.asarray(pose[key], dtype=np.float64).reshape(shape)
        return cls(bool(d["localized"]), d.get("reason"), arr("R", (3, 3)), arr("t", (3,)),
                   arr("qvec", (4,)), int(d.get("inliers", 0)), int(d.get("n_correspondences", 0)),
                   d.get("model"), np.asarray(d["K"], dtype=np.float64).reshape(3, 3),
                   d.get("intrinsics_source", ""), d.get("map", ""), d.get("checksum", ""),
                   tuple(d.get("db_images") or ()), tuple(d.get("retrieved") or ()),
                   dict(d.get("timings") or {}), dict(d.get("settings") or {}), d)
