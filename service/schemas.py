"""Request options and response bodies of the API (pydantic), with their conventions.

Coordinates: pixels of the images as sent (after their EXIF orientation is
applied), x to the right, y down, the centre of the top-left pixel at (0, 0); so
the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].  Boxes are [x0, y0, x1, y1] in
the same pixels.  Times are seconds.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from a2pm.area_matchers import available_area_matchers
from a2pm.auto_area import make_auto_conf
from a2pm.errors import ConfigError
from a2pm.localize.localize import default_conf as localize_defaults
from a2pm.point_matchers import available_matchers

__all__ = ["MatchOptions", "MatchResponse", "LocalizeOptions", "LocalizeResponse", "MapOut",
           "MapsResponse", "MapUploadResponse", "ImageResponse", "InfoResponse", "ErrorResponse",
           "HealthResponse", "MATCHERS", "AREAS", "MATCH_AREAS", "COORDINATES"]

MATCHERS = tuple(available_matchers())
AREAS = tuple(available_area_matchers())
MatcherName = Literal[MATCHERS]  # type: ignore[valid-type]
AreaName = Literal[AREAS]  # type: ignore[valid-type]
#: what a match's area may be: the area methods and "auto" (a2pm.auto_area)
MATCH_AREAS = (*AREAS, "auto")
MatchAreaName = Literal[MATCH_AREAS]  # type: ignore[valid-type]
COORDINATES = ("pixels of the image as sent (EXIF orientation applied), x right, y down, "
               "the centre of the top-left pixel at (0, 0)")


def _check_K(value, name: str):
    if value is None:
        return None
    K = np.asarray(value, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix (a list of 3 rows of 3 numbers), "
                         f"got shape {list(K.shape)}")
    if not np.isfinite(K).all():
        raise ValueError(f"{name} holds non-finite values")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(np.linalg.det(K)) < 1e-12:
        raise ValueError(f"{name} is singular or has a non-positive focal length")
    return value


class MatchOptions(BaseModel):
    """The ``options`` form field of ``POST /v1/match``: a JSON object, every key optional."""

    model_config = ConfigDict(extra="forbid")

    area: MatchAreaName | None = Field(
        None, description="area method: 'dmesa' (A2PM, dense area matching), 'mesa' (A2PM, "
        "graph-cut area matching), 'none' (plain whole-image matching) or 'auto' (the whole "
        "images first, the areas only where that match is weak: the answer's area_used and "
        "auto_reason say what ran and why); default: the service's")
    matcher: MatcherName | None = Field(None, description="point matcher; default: the service's")
    size: int | None = Field(None, ge=32, le=4096, description="point-matcher input size: the longer "
                                                             "side of a whole image, the side of an area crop (px)")
    K0: list[list[float]] | None = Field(None, description="3x3 intrinsics of image 0, in its pixels "
                                                           "as sent; with K1 the answer is R, t (essential)")
    K1: list[list[float]] | None = Field(None, description="3x3 intrinsics of image 1")
    max_matches: int | None = Field(None, ge=1, description="keep the most confident N matches")
    max_areas: int | None = Field(None, ge=1, le=64,
                                  description="area pairs point-matched (fusion; default 2, SPEC 6)")
    max_keypoints: int | None = Field(None, ge=16, le=32768,
                                      description="keypoints per image of the point matcher")
    crop_keypoints: int | None = Field(
        None, ge=64, le=32768, description="LightGlue matchers: the keypoints of an area crop at "
        "the full crop size, fewer for a smaller crop (fusion; default 1024; at most "
        "max_keypoints)")
    crop_features: Literal["auto", "extract", "shared"] | None = Field(
        None, description="area methods: 'extract' extracts each area crop anew; 'shared' "
        "takes a crop's keypoints from its image's features, extracted once per image and "
        "pyramid level and cached, so an image in many pairs is extracted once "
        "(a2pm/fusion/shared.py); 'auto' (default): the matcher's own (shared for "
        "aliked_lightglue, extract for the XFeat family)")
    consistency: Literal["global", "consensus", "median", "mean"] | None = Field(
        None, description="GAM consistency of an area pair (see a2pm/fusion/_conf.py)")
    mesa_max_energy: float | None = Field(
        None, ge=0, le=1, description="area 'mesa' only: T_Emax, the highest global energy of an "
        "area match (paper: 0.35 indoor, the default; 0.30 outdoor; 0.25 driving)")
    estimator: Literal["opencv", "poselib"] | None = Field(
        None, description="robust estimator of the pose (E) or F: 'opencv' (MAGSAC++) or "
        "'poselib' (LO-RANSAC); default: the service's")
    estimator_threshold: float | None = Field(
        None, gt=0, le=100, description="the estimator's inlier threshold (px: at `size` for E, "
        "in the images as sent for F); default: the estimator's own (opencv 0.5 px for E, "
        "poselib 1 px; 1 px for F)")

    auto_conf: dict[str, Any] | None = Field(
        None, description="area 'auto' only: the rule's settings over its defaults (area: "
        "dmesa or mesa, min_inliers, min_inlier_ratio, min_coverage, max_rotation_deg (looked "
        "at only with K0 and K1), f_threshold_px, grid; a2pm/auto_area.py)")
    timeout_s: float | None = Field(None, gt=0, le=3600, description="this request's deadline (s, "
                                    "queue wait included; 504 past it), at most the service's")

    @field_validator("K0")
    @classmethod
    def _k0(cls, v):
        return _check_K(v, "K0")

    @field_validator("K1")
    @classmethod
    def _k1(cls, v):
        return _check_K(v, "K1")

    def for_worker(self, defaults: dict) -> dict:
        """The keyword settings of :meth:`a2pm.pipeline.Pipeline.match`."""
        if (self.K0 is None) != (self.K1 is None):
            from .errors import InvalidOption
            missing = "K1" if self.K1 is None else "K0"
            raise InvalidOption(f"options.{missing}: give both K0 and K1, or neither",
                                field=f"options.{missing}")
        fusion = {k: v for k, v in (("max_areas", self.max_areas),
                                    ("crop_keypoints", self.crop_keypoints),
                                    ("crop_features", self.crop_features),
                                    ("consistency", self.consistency)) if v is not None}
        area = self.area or defaults["area"]
        area_conf = None
        if self.mesa_max_energy is not None:
            if area != "mesa":
                from .errors import InvalidOption
                raise InvalidOption(f"options.mesa_max_energy applies to area 'mesa' only, but "
                                    f"area is {area!r}", field="options.mesa_max_energy")
            area_conf = {"max_energy": self.mesa_max_energy}
        if self.auto_conf is not None:
            from .errors import InvalidOption
            if area != "auto":
                raise InvalidOption(f"options.auto_conf applies to area 'auto' only, but area "
                                    f"is {area!r}", field="options.auto_conf")
            try:
                make_auto_conf(self.auto_conf)
            except ConfigError as exc:
                raise InvalidOption(exc.message, field=f"options.{exc.field}") from None
        return {"area": area, "auto_conf": self.auto_conf, "matcher": self.matcher or defaults["matcher"],
                "size": self.size or defaults["size"], "K0": self.K0, "K1": self.K1,
                "max_matches": self.max_matches,
                "matcher_conf": {"max_keypoints": self.max_keypoints} if self.max_keypoints else None,
                "area_conf": area_conf, "fusion_conf": fusion or None,
                "estimator": self.estimator or defaults.get("estimator", "opencv"),
                "estimator_threshold": self.estimator_threshold}


class ErrorDetail(BaseModel):
    code: str = Field(description="machine-readable: invalid_input, invalid_option, not_found, "
                                  "unauthorized, payload_too_large, unsupported_media, overloaded, "
                                  "not_ready, deadline_exceeded, worker_died, internal_error, ...")
    message: str = Field(description="what was wrong and what is allowed")
    field: str | None = Field(None, description="the form field or option it is about")
    reason: str | None = Field(None, description="code invalid_archive: why the map archive was "
                                                 "refused (corrupt, truncated, unsafe_path, link, "
                                                 "oversize, not_a_map, checksum, exists)")


class ErrorResponse(BaseModel):
    error: ErrorDetail


class ImageMeta(BaseModel):
    id: str = Field(description="content id: blake2b of the decoded pixels (64 hex digits)")
    width: int
    height: int
    channels: int = Field(description="1 (gray) or 3 (RGB)")


class MatchesOut(BaseModel):
    count: int
    points0: list[list[float]] = Field(description="N x [x, y] in image 0: " + COORDINATES)
    points1: list[list[float]] = Field(description="N x [x, y] in image 1: " + COORDINATES)
    confidence: list[float] = Field(description="N values in [0, 1], higher is better")


class AreaOut(BaseModel):
    box0: list[float] = Field(description="[x0, y0, x1, y1] in image 0: " + COORDINATES)
    box1: list[float] = Field(description="[x0, y0, x1, y1] in image 1")
    score: float | None = Field(None, description="the area matcher's score of the pair, in [0, 1], "
                                                  "higher is better (null when unknown)")
    matches: int = Field(description="point matches inside both boxes")
    inliers: int = Field(description="inliers of the area pair's own F (0 when none was fitted)")
    kept: bool = Field(description="GAM kept the area pair's matches")
    status: str = Field(description="kept, inconsistent, few_matches, no_model, few_inliers, invalid_box")
    mean_sampson: float | None = Field(None, description="mean Sampson distance of its inliers (px)")
    consistency: float | None = Field(None, description="geometric consistency (px)")
    window0: list[float] | None = Field(None, description="crop window in image 0 (px)")
    window1: list[float] | None = Field(None, description="crop window in image 1 (px)")


class PoseOut(BaseModel):
    model: Literal["essential", "fundamental"] = Field(
        description="'essential' when K0 and K1 were given (R, t), else 'fundamental' (F)")
    R: list[list[float]] | None = Field(None, description="3x3 rotation, X1 = R X0 + t (camera 0 "
                                                          "to camera 1); null when no pose was found")
    t: list[float] | None = Field(None, description="unit translation, X1 = R X0 + t")
    F: list[list[float]] | None = Field(None, description="3x3 fundamental matrix, x1^T F x0 = 0 "
                                                          "in pixels as sent (model 'fundamental')")
    n_inliers: int = Field(description="matches consistent with the model")
    inlier_mask: list[bool] | None = Field(None, description="per match, in the order of matches")


class JobOut(BaseModel):
    job: str = Field(description="prepare0 / prepare1 (one image's products, on its own worker), "
                                 "prepare (an upload's), match")
    worker: int | None = Field(None, description="index of the worker (replica) that ran it")
    worker_pid: int | None = None
    queue: float = Field(description="seconds it waited for a worker (replica)")
    seconds: float = Field(description="seconds it ran")
    cpu: float | None = Field(None, description="CPU seconds of its worker process meanwhile "
                                                "(on a loaded machine: what it would take alone)")
    started: float | None = Field(None, description="wall clock (Unix s) it started in its worker")
    ended: float | None = Field(None, description="wall clock (Unix s) it ended in its worker")
    stages: dict[str, float] = Field(description="seconds per stage in the job")
    cache_hits: dict[str, bool] = Field(description="which products it found cached")
    threads: int | None = Field(None, description="torch threads it ran on when more than its "
                                                  "worker's own: a split match borrows the "
                                                  "other idle worker's core")


class ScreenedOut(BaseModel):
    box0: list[float] = Field(description="[x0, y0, x1, y1] in image 0")
    box1: list[float] = Field(description="[x0, y0, x1, y1] in image 1")
    score: float | None = Field(None, description="the area matcher's score of the pair")
    direction: str = Field(description="which image's area was matched into the other")


class MatchResponse(BaseModel):
    image0: ImageMeta
    image1: ImageMeta
    matches: MatchesOut
    areas: list[AreaOut] = Field(description="area pairs that were point-matched; empty for area 'none'")
    n_area_pairs: int = Field(description="area pairs the area method found")
    screened_out: list[ScreenedOut] = Field(
        [], description="the area pairs the fusion's support screen dropped before point "
        "matching (not enough whole-image matches support them); the others of n_area_pairs "
        "are in areas, or were not point-matched (max_areas)")
    fallback_used: bool = Field(description="no area pair was kept: the whole-image matches are returned")
    area_used: str = Field("none", description="the area method that ran: none, dmesa or mesa "
                                               "(with area 'auto': the rule's choice)")
    auto_reason: dict[str, Any] | None = Field(
        None, description="area 'auto': the whole-image match's figures (n_matches, n_inliers, "
        "inlier_ratio, coverage, mean_confidence), the thresholds, which were weak and the "
        "choice; null otherwise")
    pose: PoseOut
    timings: dict[str, float] = Field(description="seconds per stage, plus queue, decode, total")
    cache_hits: dict[str, bool] = Field(
        description="per image and cached product, whether it was cached before this request: "
                    "features0 / features1 (the point matcher's whole-image features, every "
                    "sparse matcher, plain matching too), segmentation0 / segmentation1 (when "
                    "the areas ran)")
    settings: dict[str, Any] = Field(description="the settings used")
    versions: dict[str, Any] = Field(description="code and model versions")
    worker_pid: int
    jobs: list[JobOut] = Field(description="the jobs the request ran, the match last")
    prepare: str = Field(description="how the images were prepared: split (each on its own "
                                     "worker at once, then the match), or by the match job: "
                                     "busy, seen, same, plain, off, fallback")


class ImageResponse(ImageMeta):
    area: str = Field(description="area method whose per-image products were computed")
    cache_hits: dict[str, bool] = Field(description="which products were cached already")
    seconds: float
    worker_pid: int | None = Field(None, description="process id of the worker (replica) "
                                                     "that prepared the image")
    jobs: list[JobOut] = Field(default_factory=list, description="the prepare job")


class WorkerOut(BaseModel):
    index: int
    pid: int | None
    ready: bool
    busy: bool
    jobs: int
    threads: int
    warmup_s: float | None = Field(None, description="seconds the warm-up match took")
    warmup_error: str | None = Field(None, description="why the warm-up match failed, if it did")
    node: str | None = Field(None, description="engine ray: the node's address")
    replica_id: str | None = Field(None, description="engine ray: Serve's replica id")
    state: str | None = Field(None, description="engine ray: Serve's replica state")


class InfoResponse(BaseModel):
    matchers: list[str]
    area_methods: list[str]
    defaults: dict[str, Any]
    limits: dict[str, Any]
    versions: dict[str, Any]
    workers: list[WorkerOut]
    coordinates: str
    auth: bool = Field(description="whether /v1/* needs the X-API-Key header")
    engine: str = Field("embedded", description="what runs the jobs: embedded (worker "
                                                "processes) or ray (Ray Serve replicas)")
    shared_store: str | None = Field(None, description="redis when images and per-image "
                                                       "products are shared through Redis")


class HealthResponse(BaseModel):
    status: str
    workers: int = 0
    workers_ready: int = 0
    draining: bool = False
    engine: str | None = None
    detail: str | None = None


# ----------------------------------------------------------------------------- localization

class LocalizeOptions(BaseModel):
    """The ``options`` form field of ``POST /v1/localize``: a JSON object, every key optional
    (defaults: :data:`a2pm.localize.default_conf`, the map's matcher, size and matcher settings)."""

    model_config = ConfigDict(extra="forbid")

    K: list[list[float]] | None = Field(None, description="3x3 intrinsics of the query, in its "
                                                          "pixels as sent; without it EXIF's focal "
                                                          "length, else estimated with the pose")
    k: int | None = Field(None, ge=1, le=100, description="database images retrieved and matched "
                                                          f"(default {localize_defaults['k']})")
    covisibility: int | None = Field(None, ge=0, le=100,
                                     description="more database images, by covisibility with "
                                                 "the retrieved ones "
                                                 f"(default {localize_defaults['covisibility']})")
    area: AreaName | None = Field(None, description="area method of the query-database matching "
                                                    f"(default '{localize_defaults['area']}')")
    matcher: MatcherName | None = Field(None, description="point matcher; default: the map's")
    size: int | None = Field(None, ge=32, le=4096, description="point-matcher input size (px); "
                                                             "default: the map's")
    max_matches: int | None = Field(None, ge=1, description="matches kept per database image")
    max_keypoints: int | None = Field(None, ge=16, le=32768,
                                      description="keypoints per image of the point matcher")
    min_inliers: int | None = Field(None, ge=4, le=100000,
                                    description="inliers needed to answer localized "
                                                f"(default {localize_defaults['min_inliers']})")
    max_error_px: float | None = Field(None, gt=0, le=100,
                                       description="RANSAC reprojection threshold (px, "
                                                f"default {localize_defaults['max_error_px']:g})")
    rotations: list[int] | None = Field(
        None, description="in-plane turns (deg, among 0, 90, 180, 270, 0 first): a database "
                          "image whose upright match lifts too few 2D-3D correspondences is "
                          "matched with the query turned together, then turned against it (a "
                          "query rolled against the map); default: the map's own ([0], or "
                          "[0, 180] for a map built with --rotations 0,180)")
    timeout_s: float | None = Field(None, gt=0, le=3600, description="this request's deadline "
                                    "(s, queue wait included; 504 past it), at most the service's")

    @field_validator("K")
    @classmethod
    def _k(cls, v):
        return _check_K(v, "K")

    @field_validator("rotations")
    @classmethod
    def _rotations(cls, v):
        if v is None:
            return None
        from a2pm.sfm.match import check_rotations
        try:
            return list(check_rotations(v, 1))
        except ConfigError as exc:
            raise ValueError(str(exc)) from None


class CamFromWorld(BaseModel):
    R: list[list[float]] = Field(description="3x3 rotation: x_cam = R X + t, X in the map's frame")
    t: list[float] = Field(description="translation (the map's units)")
    qvec: list[float] = Field(description="R as a unit quaternion (w, x, y, z), w >= 0 (COLMAP)")


class LocalizeResponse(BaseModel):
    localized: bool
    reason: str | None = Field(None, description="why not localized (too few matches, "
                                                 "correspondences or inliers)")
    map: str = Field(description="the map's id")
    checksum: str = Field(description="the map version's checksum (sha256 of its map.json)")
    cam_from_world: CamFromWorld | None = None
    inliers: int = Field(description="inlier 2D-3D correspondences of the pose")
    n_correspondences: int
    model: int | None = Field(None, description="the map's reconstruction the pose is in")
    intrinsics_source: Literal["request", "exif", "inferred"]
    K: list[list[float]] = Field(description="the intrinsics used (refined when inferred)")
    retrieved: list[dict[str, Any]] = Field(description="database images matched: name, score")
    db_images: list[dict[str, Any]] = Field(description="per matched database image: name, "
                                                        "matches, correspondences, inliers")
    image: ImageMeta
    timings: dict[str, float] = Field(description="seconds: decode, queue, load (the map "
                                                  "loaded / warmed on this worker, 0 when it "
                                                  "was), features, retrieval, matching, "
                                                  "correspondences, pose, total")
    settings: dict[str, Any] = Field(description="the localization settings used")
    worker_pid: int | None = None


class MapVersion(BaseModel):
    version: int
    checksum: str
    created: str = Field(description="when it became a version (UTC, ISO 8601)")
    source: str = Field(description="upload, or folder: one put in the maps dir by hand")
    images: int = Field(description="database images")
    images_added: list[str] = Field(description="database images it has that the version "
                                                "before did not")


class MapOut(BaseModel):
    id: str
    checksum: str = Field(description="sha256 of the map's map.json (which lists every "
                                      "file's sha256)")
    images: int = Field(description="database images")
    reconstructions: list[dict[str, Any]] = Field(description="id, n_images, n_points3d, "
                                                              "mean_reprojection_error_px")
    matcher: str | None = Field(None, description="the matcher the map was built with")
    size: int | None = None
    settings: dict[str, Any] = Field(description="what the map was built with")
    created: str | None = None
    bytes: int = Field(description="the map's files together")
    version: int = Field(1, description="the version served now (numbers only grow; a map "
                                        "put in the maps dir by hand is version 1)")
    history: list[MapVersion] | None = Field(None, description="GET /v1/maps/{id} and "
                                             "rollback: the versions kept, oldest first, the "
                                             "last the current one")


class ExtendOptions(BaseModel):
    """The ``options`` form field of ``POST /v1/maps/{id}/images``: a JSON object, every key
    optional (defaults: :data:`a2pm.localize.extend.default_conf` and the localization's)."""

    model_config = ConfigDict(extra="forbid")

    K: dict[str, list[list[float]]] | None = Field(
        None, description="3x3 intrinsics per image, by its file name; an image without one: "
                          "EXIF's focal length, else estimated with its pose")
    k: int | None = Field(None, ge=1, le=100, description="database images each new image is "
                                                          "matched with (default "
                                                          f"{localize_defaults['k']})")
    min_inliers: int | None = Field(None, ge=4, le=100000,
                                    description="pose inliers an image needs to be added "
                                                f"(default {localize_defaults['min_inliers']})")
    max_error_px: float | None = Field(None, gt=0, le=100, description="its RANSAC threshold")

    @field_validator("K")
    @classmethod
    def _check_K(cls, value):
        for name, K in (value or {}).items():
            a = np.asarray(K, dtype=float) if K else np.zeros(0)
            if a.shape != (3, 3) or not np.isfinite(a).all() or a[0, 0] <= 0 or a[1, 1] <= 0:
                raise ValueError(f"K of {name!r} must be a 3x3 intrinsics matrix with positive, "
                                 "finite focal lengths")
        return value


class ExtendAdded(BaseModel):
    name: str
    model: int = Field(description="the reconstruction it joined")
    inliers: int = Field(description="its pose's inliers (as /v1/localize)")
    intrinsics_source: str
    keypoints: int
    observations: int = Field(description="existing 3D points it observes")
    tracks_extended: int = Field(description="database keypoints its matches added to tracks")
    points_added: int = Field(description="3D points triangulated through it")
    observations_dropped: int = Field(description="observations beyond the reprojection "
                                                  "limit after the refinement")
    reprojection_error_px: dict[str, float | None] = Field(
        description="its mean reprojection error before and after the refinement")
    seconds: dict[str, float]


class ExtendRefused(BaseModel):
    name: str
    reason: Literal["duplicate", "name_taken", "not_localized"]
    message: str


class MapExtendResponse(MapOut):
    added: list[ExtendAdded]
    refused: list[ExtendRefused] = Field(description="images not added, each with why")
    points_added: int
    reprojection_error_px: dict[str, float | None] = Field(
        description="the reconstructions' mean reprojection error before and after")
    extended: bool = Field(description="a new version was made (false: nothing was added)")
    seconds: float


class MapsResponse(BaseModel):
    maps: list[MapOut]


class MapUploadResponse(MapOut):
    replaced: bool = Field(description="a map with this id was there and is replaced")
    seconds: float
