"""The area-matcher interface: two images and their area graphs in, area pairs out."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, MutableMapping

import numpy as np
import torch

from ..area_graph import AreaGraph
from ..cache import Cache, NullCache
from ..config import merge_conf
from ..device import resolve_device
from ..errors import InputError
from ..image_io import check_image

__all__ = ["AreaMatch", "AreaMatcher", "DIRECTIONS"]

logger = logging.getLogger(__name__)

DIRECTIONS = ("0to1", "1to0")


def _box(value: Any, field: str) -> tuple[float, float, float, float]:
    try:
        box = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{field} must be four numbers (x0, y0, x1, y1)", field=field) from None
    if len(box) != 4 or not all(math.isfinite(v) for v in box):
        raise InputError(f"{field} must be four finite numbers, got {value!r}", field=field)
    if box[2] <= box[0] or box[3] <= box[1]:
        raise InputError(f"{field} is empty or inverted: {box}", field=field)
    return box


@dataclass(frozen=True)
class AreaMatch:
    """One matched pair of areas.

    ``box0`` / ``box1``: ``(x0, y0, x1, y1)`` in pixels of the original image 0 / 1
    (x1, y1 exclusive).  ``score`` in [0, 1], higher is better (each matcher
    documents what it measures).  ``direction``: ``"0to1"`` when the source area
    came from image 0's graph, ``"1to0"`` when it came from image 1's.
    """

    box0: tuple[float, float, float, float]
    box1: tuple[float, float, float, float]
    score: float
    direction: str

    def __post_init__(self):
        object.__setattr__(self, "box0", _box(self.box0, "box0"))
        object.__setattr__(self, "box1", _box(self.box1, "box1"))
        score = float(self.score)
        if not 0.0 <= score <= 1.0:
            raise InputError(f"score must be in [0, 1], got {self.score!r}", field="score")
        object.__setattr__(self, "score", score)
        if self.direction not in DIRECTIONS:
            raise InputError(f"direction must be one of {', '.join(DIRECTIONS)}, "
                             f"got {self.direction!r}", field="direction")

    def to_dict(self) -> dict:
        return {"box0": list(self.box0), "box1": list(self.box1), "score": self.score,
                "direction": self.direction}


class AreaMatcher:
    """Base class of the area matchers.

    Subclasses set ``name`` and ``default_conf`` and implement ``_match``.  The
    configuration is merged once at construction and never mutated.  ``cache``
    keeps per-image intermediate results across calls (content-addressed, see
    :mod:`a2pm.cache`); the default keeps nothing.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[Mapping[str, Any]] = {}
    #: whether the matcher uses area graphs (False: the pipeline can skip segmentation,
    #: and ``graph0`` / ``graph1`` may be None)
    needs_graphs: ClassVar[bool] = True

    def __init__(self, conf: Mapping[str, Any] | None = None,
                 device: str | torch.device = "auto", cache: NullCache | Cache | None = None):
        self.conf = merge_conf(self.default_conf, conf, owner=f"area matcher '{self.name}'")
        self.device = resolve_device(device)
        self.cache = cache if cache is not None else Cache.disabled()

    def match_areas(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph | None,
                    graph1: AreaGraph | None, timings: MutableMapping[str, float] | None = None,
                    counts: MutableMapping[str, int] | None = None) -> list[AreaMatch]:
        """Match the areas of ``graph0`` (of ``image0``) with those of ``graph1``.

        Each graph must have been built for its image's size.  ``timings``, when
        given, receives the seconds spent per stage (keys documented by each
        matcher, plus ``"total"``); ``counts``, when given, the matcher's work counters
        (MESA: similarity evaluations; others: none).
        """
        image0 = check_image(image0, "image0")
        image1 = check_image(image1, "image1")
        for field, graph, image in (("graph0", graph0, image0), ("graph1", graph1, image1)):
            if graph is None and not self.needs_graphs:
                continue
            if not isinstance(graph, AreaGraph):
                raise InputError(f"{field} must be an AreaGraph, got {type(graph).__name__}",
                                 field=field)
            size = (float(image.shape[1]), float(image.shape[0]))
            if tuple(graph.image_size) != size:
                raise InputError(f"{field} was built for a {graph.image_size[0]:g}x"
                                 f"{graph.image_size[1]:g} image, but the image is "
                                 f"{size[0]:g}x{size[1]:g}", field=field)
        stage: dict[str, float] = {}
        tally: dict[str, int] = {}
        start = time.perf_counter()
        with torch.inference_mode():
            out = self._match(image0, image1, graph0, graph1, stage, tally)
        stage["total"] = time.perf_counter() - start
        if timings is not None:
            timings.update(stage)
        if counts is not None:
            counts.update(tally)
        logger.debug("%s: %d area matches in %.3f s", self.name, len(out), stage["total"])
        return out

    def _match(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph,
               graph1: AreaGraph, timings: dict[str, float], counts: dict[str, int]
               ) -> list[AreaMatch]:
        raise NotImplementedError

    def prepare(self, image: np.ndarray) -> None:
        """Compute and cache what this matcher keeps per image (nothing by default), so
        that a later ``match_areas`` with the image finds it in the cache."""

    def describe(self) -> dict:
        return {"name": self.name, "conf": dict(self.conf), "device": str(self.device)}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({dict(self.conf)})"
