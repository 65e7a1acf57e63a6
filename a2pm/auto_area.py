"""``area="auto"``: run the area stage only where the whole-image match is weak.

The pipeline matches the whole images first (the fusion needs that match anyway, for its
support screen and its fallback); :func:`evidence` reads that match's own figures and
:func:`decide` turns them into the area method to run (``"none"``: the whole-image match
is the answer, and neither image is segmented).

Evidence, all of the whole-image match at the point matcher's input size (longer side
``size``, so that a threshold means the same at every image resolution):

- ``n_matches``: the matcher's matches;
- ``n_inliers`` / ``inlier_ratio``: the inliers of a fundamental matrix (MAGSAC++,
  ``f_threshold_px`` at ``size``), and their share of ``n_matches``;
- ``coverage``: the smaller over the two images of the share of ``grid`` x ``grid`` cells
  that hold an inlier (how much of each image the model speaks for);
- ``mean_confidence``: the matcher's mean score over its matches;
- ``rotation_deg``: with K0 and K1, the angle of the relative rotation of the whole-image
  match's pose (the pose protocol: E with MAGSAC++ at ``size``); None without intrinsics
  or without a pose.  Areas pay most between views far apart (wide baselines, object
  rings), and the inlier figures of such pairs can look as good as a near pair's.

The rule (thresholds fit on half of the dev pose sets' pairs; README, "Defaults"): areas
run when the inliers are fewer than ``min_inliers``, or their ratio is below
``min_inlier_ratio``, or, with K, the views are more than ``max_rotation_deg`` apart;
without K (or with ``max_rotation_deg`` 180) the coverage stands in for the rotation: areas
when the inliers cover less than ``min_coverage`` of an image.  Fit with the rotation, the
coverage added nothing (its best threshold there was 0); fit without it, the coverage was
the second figure the rule needs (README, "area=auto").
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .config import merge_conf
from .errors import ConfigError
from .geometry import estimate_fundamental, pose_at_size, rotation_error_deg, scale_points
from .image_io import longer_side_scale
from .point_matchers import Matches

__all__ = ["default_conf", "make_auto_conf", "parse_auto_conf", "evidence", "decide",
           "AREA_CHOICES"]

#: the area methods the rule may run
AREA_CHOICES = ("dmesa", "mesa")

#: thresholds fit on the even-indexed pairs of the dev pose sets (scripts/fit_auto_rule.py;
#: README, "Defaults"): the best mean AUC@10 of the rule's simulation there
default_conf: Mapping[str, Any] = {
    "area": "dmesa",            # the area method run when the evidence is weak
    "min_inliers": 0,           # fewer F inliers: areas (0: not looked at; the fit chose 0)
    "min_inlier_ratio": 0.7,    # a smaller inlier share: areas
    "min_coverage": 0.5,        # less of either image's grid cells holding an inlier: areas;
                                # looked at only where the rotation is not (no K, or 180)
    "max_rotation_deg": 20.0,   # views further apart (known K only): areas (180: not looked at)
    "f_threshold_px": 1.0,      # F's inlier threshold, pixels at the matcher's input size
    "grid": 8,                  # coverage cells per image side
}


def make_auto_conf(conf: Mapping[str, Any] | None) -> Mapping[str, Any]:
    """:data:`default_conf` with ``conf``'s overrides, checked; a ``ConfigError`` naming the
    field (``auto_conf.KEY``) for an unknown key or a bad value."""
    try:
        merged = merge_conf(default_conf, conf, owner="auto_conf")
    except ConfigError as exc:
        raise ConfigError(exc.message, field=f"auto_conf.{exc.field}") from None
    if merged["area"] not in AREA_CHOICES:
        raise ConfigError(f"auto_conf.area must be one of {', '.join(AREA_CHOICES)}, "
                          f"got {merged['area']!r}", field="auto_conf.area")
    for key in ("min_inliers", "grid"):
        if merged[key] < (1 if key == "grid" else 0):
            raise ConfigError(f"auto_conf.{key} must be {'positive' if key == 'grid' else '>= 0'},"
                              f" got {merged[key]!r}", field=f"auto_conf.{key}")
    if not 0.0 <= merged["max_rotation_deg"] <= 180.0:
        raise ConfigError(f"auto_conf.max_rotation_deg must be in 0..180, got "
                          f"{merged['max_rotation_deg']!r}", field="auto_conf.max_rotation_deg")
    for key in ("min_inlier_ratio", "min_coverage"):
        if not 0.0 <= merged[key] <= 1.0:
            raise ConfigError(f"auto_conf.{key} must be in 0..1, got {merged[key]!r}",
                              field=f"auto_conf.{key}")
    if not merged["f_threshold_px"] > 0:
        raise ConfigError(f"auto_conf.f_threshold_px must be positive, got "
                          f"{merged['f_threshold_px']!r}", field="auto_conf.f_threshold_px")
    return merged


def parse_auto_conf(text: str | None) -> dict | None:
    """A command line's ``--auto-conf`` (a JSON object) as a dict, checked (None: none given)."""
    if text is None:
        return None
    import json
    try:
        conf = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"--auto-conf must be a JSON object: {exc}", field="auto_conf") from None
    if not isinstance(conf, dict):
        raise ConfigError(f"--auto-conf must be a JSON object, got {text!r}", field="auto_conf")
    make_auto_conf(conf)
    return conf


def _cells(points: np.ndarray, shape, grid: int) -> float:
    """Share of the ``grid`` x ``grid`` cells of an image of ``shape`` holding a point."""
    if len(points) == 0:
        return 0.0
    h, w = shape[:2]
    cx = np.clip((points[:, 0] + 0.5) * grid / w, 0, grid - 1).astype(int)
    cy = np.clip((points[:, 1] + 0.5) * grid / h, 0, grid - 1).astype(int)
    return len(np.unique(cy * grid + cx)) / float(grid * grid)


def evidence(matches: Matches, shape0, shape1, size: int,
             conf: Mapping[str, Any] | None = None, K0=None, K1=None,
             pose=None) -> dict[str, Any]:
    """The whole-image match's figures (module docstring); ``matches`` in pixels of the
    images as given (``shape0`` / ``shape1``); ``conf``: from :func:`make_auto_conf`;
    ``K0`` / ``K1``: the intrinsics of the images as given, or None; ``pose``: that match's
    :class:`~a2pm.geometry.Pose` when the caller has estimated it already (the pipeline,
    whose answer it is when the areas are skipped), else estimated here from K0 and K1."""
    conf = default_conf if conf is None else conf
    n = len(matches)
    inliers = np.zeros(n, dtype=bool)
    rotation = None
    if n >= 8:
        s0, s1 = longer_side_scale(shape0, size), longer_side_scale(shape1, size)
        _, mask = estimate_fundamental(scale_points(matches.points0, s0),
                                       scale_points(matches.points1, s1), conf["f_threshold_px"])
        if mask is not None:
            inliers = np.asarray(mask, dtype=bool)
        if pose is None and K0 is not None and K1 is not None:
            pose = pose_at_size(matches.points0, matches.points1, shape0, shape1, K0, K1, size)
        if pose is not None:
            rotation = rotation_error_deg(pose.R, np.eye(3))
    n_in = int(inliers.sum())
    grid = conf["grid"]
    coverage = min(_cells(matches.points0[inliers], shape0, grid),
                   _cells(matches.points1[inliers], shape1, grid))
    return {"n_matches": n, "n_inliers": n_in, "inlier_ratio": n_in / n if n else 0.0,
            "coverage": coverage,
            "mean_confidence": float(matches.confidence.mean()) if n else 0.0,
            "rotation_deg": rotation}


def decide(figures: Mapping[str, Any], conf: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """``(area method to run or "none", auto_reason)``: the figures, the thresholds they
    were held against and which of them asked for areas (``weak``: a figure under its
    minimum, or ``rotation_deg`` over its maximum; the coverage only where the rotation is
    not looked at)."""
    rotation = figures.get("rotation_deg")
    by_rotation = rotation is not None and conf["max_rotation_deg"] < 180.0
    weak = [name for name, key, value in (
        ("n_inliers", "min_inliers", figures["n_inliers"]),
        ("inlier_ratio", "min_inlier_ratio", figures["inlier_ratio"]),
        ("coverage", "min_coverage", None if by_rotation else figures["coverage"]))
        if value is not None and value < conf[key]]
    if by_rotation and rotation > conf["max_rotation_deg"]:
        weak.append("rotation_deg")
    chosen = conf["area"] if weak else "none"
    reason = {"figures": dict(figures),
              "thresholds": {k: conf[k] for k in ("min_inliers", "min_inlier_ratio",
                                                   "min_coverage", "max_rotation_deg",
                                                   "f_threshold_px", "grid")},
              "weak": weak, "area_used": chosen}
    return chosen, reason
