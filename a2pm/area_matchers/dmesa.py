"""DMESA: dense area matching from patch matches (SPEC section 5).

For each source area (the nodes of image 0's graph at the point-matching level
l* = 1; then image 1's nodes at l* with IoU < 0.8 to every target area already
found):

1. Patch matches, area -> image: the area's square crop against the whole target
   image (:class:`~a2pm.area_matchers.coarse.CoarseMatcher`), all areas of an
   image in one network batch, the target's descriptor map computed once.
2. Matching distribution in the target: mu_k = patch centre,
   Sigma_k = diag(w_p / c_k, h_p / c_k), w_p = h_p = 8, pi_k = 1/K.
3. Cycle consistency, image -> area: the target image's patches matched against
   the whole source image (once per pair; the same dual-softmax MNN relation
   serves both directions); the reverse matches landing inside the source area
   are the observations: ``samples_per_match`` draws from N(point, Sigma) around
   each of their target-side points (seeded RNG).  S_EM EM steps starting from
   the forward GMM.  The same on the source side (initial GMM on the forward
   matches' source points, observations around the reverse matches' source
   points) refines the source area.  Without reverse matches the forward GMM
   is used unrefined.  Covariances stay diagonal in the M-step and the E-step
   looks at the ``em_neighbours`` components nearest each reverse match
   (**choice**, see :mod:`a2pm.area_matchers.gmm`): cost O(samples x 16), not
   O(samples x K).
4. p(x) on a grid (``grid_stride`` px in the working frame), normalised to a
   maximum of 1, thresholded at T_c = e^-1 / (2 pi); the box of the largest
   8-connected component, mapped back to original pixels.

Frames **(choice)**: every GMM lives in the working frame of its image (longer
side ``image_size``, 640 by default: the frame of the paper's 8 px patches),
on both sides.  Boxes go back to the original image with the per-axis scale;
in original pixels this is Sigma_orig = S Sigma S with S = diag(W/W', H/H'),
i.e. the patch size, not the variance, scales with the image.

``score`` of an :class:`AreaMatch` **(choice)**: the geometric mean of the share
of the refined distribution's mass (on the grid) inside the selected component,
target side and source side: 1 when all the matching evidence agrees on one
region in both images.

Timings (``match_areas(..., timings=d)``): ``features`` (both dense maps),
``image_matching`` (the image <-> image matches), ``crops`` (crop descriptors),
``patch_matching`` (area -> image), ``em``, ``areas`` (grid, threshold,
components), ``total``.
"""

from __future__ import annotations

import logging
import math
import time
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import torch

from ..area_graph import AreaGraph
from ..area_graph.boxes import expand_box, fit_inside, scale_boxes
from ..errors import ConfigError
from ..point_matchers.base import Matches
from ..segmentation.boxes import box_iou
from .base import AreaMatch, AreaMatcher
from .coarse import CoarseMatcher, DenseFeatures, gray_float, points_in_box
from .gmm import Mixtures, density_grid, em_diagonal, largest_component_box, pack, \
    sample_observations
from .patch_sources import patch_source

__all__ = ["DMESA", "box_iou"]

logger = logging.getLogger(__name__)

_COARSE_KEYS = tuple(CoarseMatcher.default_conf)
PATCH_MULTIPLE = 32  # working sizes are multiples of 32, so the grid stride must divide 32


class DMESA(AreaMatcher):
    """Dense area matching: patch matches -> GMM -> cycle-consistent EM -> areas."""

    name = "dmesa"
    default_conf = MappingProxyType({
        "source_level": 1,  # l*, SPEC 4 / 5: areas of 130^2..256^2 px at 640x480
        "both_directions": True,  # SPEC 5: then image 1's areas not yet covered
        "iou_skip": 0.8,  # SPEC 5: skip a source area with IoU >= 0.8 to a matched one
        # coarse patch matching (SPEC 5.1; see coarse.CoarseMatcher for the reasons)
        "patch_features": "xfeat",  # the descriptor map the patch matches come from:
                                    # "xfeat" or "aliked" (see patch_sources)
        **CoarseMatcher.default_conf,
        "temperature": None,  # None: the patch source's own (patch_sources.PATCH_SOURCES)
        "patch_size": 8.0,  # w_p = h_p, paper section "Matching distribution generation"
        "min_matches": 10,  # reference code: an area needs more than 10 patch matches
        "em_steps": 3,  # S_EM: 3 best in the paper's ablation (1 in its implementation details)
        "samples_per_match": 32,  # reference code: 32 draws around each reverse match
        "em_neighbours": 16,  # choice: E-step over the 16 components nearest each reverse
                              # match (two rings of 8 px patches); see gmm.em_diagonal
        "min_variance": 1.0,  # choice: floor on EM variances (px^2, working frame) against collapse
        "threshold": math.exp(-1) / (2 * math.pi),  # T_c, paper implementation details
        "grid_stride": 4,  # choice: p(x) on a 4 px grid of the working frame (160x120 at 640x480)
        "seed": 0,  # choice: the EM's observations are seeded, results are deterministic
        "min_area_level": None,  # option: a matched box smaller than this graph level's lower
                              # bound (130^2 at 640x480 for level 1, the source level) is grown
                              # about its centre to it (SPEC 3's expansion), on both sides.  The
                              # density box of a few confident patch matches is often 20-60 px
                              # (and the refined source box with it): a crop of that gives a
                              # point matcher nothing to work with (issue 11, indoor: 0-10
                              # matches).  Off by default: on indoor xfeat_lighterglue@640 the
                              # grown boxes gave AUC@10 62.1 against 64.5 ungrown (support
                              # selection, auto thresholds), a lower kept precision (0.90 vs
                              # 0.98) and larger crops.  None: the boxes as the density gives them
    })

    def __init__(self, conf: Mapping[str, Any] | None = None, device="auto", cache=None):
        super().__init__(conf, device, cache)
        c = self.conf
        if c["source_level"] < 0:
            raise ConfigError("source_level must be >= 0", field="source_level")
        if not 0 < c["iou_skip"] <= 1:
            raise ConfigError("iou_skip must be in (0, 1]", field="iou_skip")
        if c["patch_size"] <= 0 or c["min_variance"] <= 0:
            raise ConfigError("patch_size and min_variance must be positive", field="patch_size")
        for key, low in (("em_steps", 0), ("samples_per_match", 1), ("min_matches", 1),
                         ("em_neighbours", 1)):
            if c[key] < low:
                raise ConfigError(f"{key} must be >= {low}", field=key)
        if not 0 < c["threshold"] < 1:
            raise ConfigError("threshold must be in (0, 1)", field="threshold")
        if c["grid_stride"] < 1 or PATCH_MULTIPLE % c["grid_stride"]:
            raise ConfigError(f"grid_stride must divide {PATCH_MULTIPLE}", field="grid_stride")
        if c["min_area_level"] is not None and (
                isinstance(c["min_area_level"], bool) or not isinstance(c["min_area_level"], int)
                or not 0 <= c["min_area_level"] < len(AreaGraph.default_conf["levels"])):
            raise ConfigError("min_area_level must be None or a graph level "
                              f"(0..{len(AreaGraph.default_conf['levels']) - 1})",
                              field="min_area_level")
        coarse = {k: c[k] for k in _COARSE_KEYS if c[k] is not None}  # None: the source's own
        self.coarse = patch_source(c["patch_features"])(coarse, self.device, self.cache)

    def prepare(self, image: np.ndarray) -> None:
        """The image's dense descriptor map, into the cache."""
        with torch.inference_mode():
            self.coarse.image_features(image)

    # ------------------------------------------------------------------ flow
    def _match(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph,
               graph1: AreaGraph, timings: dict[str, float], counts: dict[str, int]
               ) -> list[AreaMatch]:
        for key in ("features", "image_matching", "crops", "patch_matching", "em", "areas"):
            timings[key] = 0.0
        level = self.conf["source_level"]
        sources0 = np.array([n.box for n in graph0.nodes_at_level(level)]).reshape(-1, 4)
        sources1 = np.array([n.box for n in graph1.nodes_at_level(level)]).reshape(-1, 4)
        if len(sources0) == 0 and (len(sources1) == 0 or not self.conf["both_directions"]):
            return []
        t = time.perf_counter()
        # gray images (17 ms a pair) only where the maps are computed for sure: without a
        # cache both the dense maps and the crops need them; with one, they are mostly found
        gray0 = gray1 = None
        if not self.coarse.cache.enabled:
            gray0, gray1 = gray_float(image0), gray_float(image1)
        feats0 = self.coarse.image_features(image0, gray0)
        feats1 = self.coarse.image_features(image1, gray1)
        timings["features"] = time.perf_counter() - t
        t = time.perf_counter()
        matches = self.coarse.match_images(feats0, feats1)
        timings["image_matching"] = time.perf_counter() - t

        out = [AreaMatch(bs, bt, score, "0to1") for bs, bt, score in
               self._direction(image0, gray0, feats0, feats1, sources0, matches, 0, timings)]
        if self.conf["both_directions"] and len(sources1):
            keep = np.ones(len(sources1), dtype=bool)
            if out:
                iou = box_iou(sources1, np.array([m.box1 for m in out]))
                keep = iou.max(axis=1) < self.conf["iou_skip"]
            reverse = Matches(matches.points1, matches.points0, matches.confidence)
            out += [AreaMatch(bt, bs, score, "1to0") for bs, bt, score in
                    self._direction(image1, gray1, feats1, feats0, sources1, reverse, 1, timings,
                                    keep)]
        return [self._grown(m, image0.shape, image1.shape) for m in out]

    def _grown(self, m: AreaMatch, shape0, shape1) -> AreaMatch:
        """``m`` with each box grown to the size of level ``min_area_level`` (if smaller) and
        its short side to a quarter of its long one (T_r = 4, SPEC 3), in the area graph's
        frame, so that the size means the same at every resolution."""
        level = self.conf["min_area_level"]
        if level is None:
            return m
        side = math.sqrt(AreaGraph.default_conf["levels"][level])
        fw, fh = AreaGraph.default_conf["frame_size"]
        boxes = []
        for box, shape in ((m.box0, shape0), (m.box1, shape1)):
            h, w = shape[:2]
            sx, sy = fw / w, fh / h
            framed = expand_box(scale_boxes(box, sx, sy)[0], side, fw, fh)
            bw, bh = framed[2] - framed[0], framed[3] - framed[1]
            short = max(bw, bh) / AreaGraph.default_conf["max_aspect"]  # T_r: no slivers
            if min(bw, bh) < short:
                cx, cy = (framed[0] + framed[2]) / 2, (framed[1] + framed[3]) / 2
                bw, bh = max(bw, short), max(bh, short)
                framed = fit_inside(np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]),
                                    fw, fh)
            boxes.append(tuple(float(v) for v in scale_boxes(framed, 1 / sx, 1 / sy)[0]))
        return AreaMatch(boxes[0], boxes[1], m.score, m.direction)

    def _direction(self, image: np.ndarray, gray: np.ndarray | None, fs: DenseFeatures,
                   ft: DenseFeatures, boxes: np.ndarray, matches: Matches, direction: int,
                   timings: dict[str, float], keep: np.ndarray | None = None
                   ) -> list[tuple[tuple, tuple, float]]:
        """Match each source box of ``image`` (those ``keep`` marks, default all) into the
        target; ``matches``: image-level patch matches, ``points0`` in the source image,
        ``points1`` in the target.  With a cache, the crops of all of ``boxes`` (the image's
        source-level areas, a per-image product) come from it; without, only the kept ones
        are computed."""
        if len(boxes) == 0 or (keep is not None and not keep.any()):
            return []
        c = self.conf
        t = time.perf_counter()
        if keep is not None and not keep.all() and not self.coarse.cache.enabled:
            boxes, keep = boxes[keep], None
        crops = self.coarse.area_crop_features(image, boxes, gray)
        if keep is not None and not keep.all():
            boxes, crops = boxes[keep], crops.subset(keep)
        timings["crops"] += time.perf_counter() - t
        t = time.perf_counter()
        forward = self.coarse.match_areas_to_image(image, boxes, ft, crops)
        timings["patch_matching"] += time.perf_counter() - t
        valid = [i for i, f in enumerate(forward) if len(f) >= c["min_matches"]]
        logger.debug("direction %d: %d source areas, %d with >= %d patch matches", direction,
                     len(boxes), len(valid), c["min_matches"])
        if not valid:
            return []

        t = time.perf_counter()
        reverse = [matches.select(points_in_box(matches.points0, boxes[i])) for i in valid]
        fwd = [forward[i] for i in valid]
        sides = []
        for side, feats, pick in ((0, ft, lambda m: m.points1), (1, fs, lambda m: m.points0)):
            work = lambda p: (p + 0.5) * feats.scale  # noqa: E731  original -> working edges
            init = Mixtures.from_points([work(pick(m)) for m in fwd],
                                        [c["patch_size"] / m.confidence for m in fwd],
                                        self.device)
            obs = [sample_observations(work(pick(m)), c["patch_size"] / m.confidence,
                                       c["samples_per_match"],
                                       np.random.default_rng([c["seed"], direction, i, side]))
                   for i, m in zip(valid, reverse)]
            samples, mask = pack(obs, (c["samples_per_match"], 2))
            mix = em_diagonal(init, torch.from_numpy(samples).to(self.device),
                              torch.from_numpy(mask).to(self.device), c["em_steps"],
                              c["min_variance"], c["em_neighbours"], c["max_elements"])
            sides.append((feats, mix))
        timings["em"] += time.perf_counter() - t

        t = time.perf_counter()
        found: list[list] = [[] for _ in valid]
        for feats, mix in sides:
            dens = density_grid(mix, feats.working_size, c["grid_stride"],
                                c["max_elements"]).cpu().numpy()
            for j in range(len(valid)):
                found[j].append(self._area(dens[j], feats))
        timings["areas"] += time.perf_counter() - t

        out = []
        for (target, source) in found:
            if target is None or source is None:
                continue
            out.append((source[0], target[0], math.sqrt(target[1] * source[1])))
        return out

    def _area(self, density: np.ndarray, feats: DenseFeatures):
        """(box in original pixels, mass share) of the density's largest component, or None."""
        got = largest_component_box(density, self.conf["threshold"], self.conf["grid_stride"])
        if got is None:
            return None
        box, mass = got
        w, h = feats.image_size
        sx, sy = feats.scale
        box = (min(max(box[0] / sx, 0.0), w), min(max(box[1] / sy, 0.0), h),
               min(max(box[2] / sx, 0.0), w), min(max(box[3] / sy, 0.0), h))
        if box[2] <= box[0] or box[3] <= box[1]:
            return None
        return box, min(max(mass, 0.0), 1.0)

