"""Segmenters built on a SAM-family model prompted by a point grid.

:class:`PointGridSegmenter` holds the settings of the area generator
(:mod:`.generator`) shared by MobileSAM and SAM; subclasses load the model and
say how to run its image encoder.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, Mapping

import numpy as np
import torch

from ..errors import ConfigError
from .base import COMMON_CONF, Segmenter, _Run
from .generator import AreaGenerator, GeneratorSettings

__all__ = ["PointGridSegmenter", "GRID_CONF"]

GRID_CONF: Mapping[str, Any] = {
    **COMMON_CONF,
    "checkpoint": None,        # choice: None = the weights the package ships (MobileSAM only)
    "points_per_side": 16,     # bench (a2pm bench segment): 16x16 keeps the boxes on CPU; paper 32
                               # (MobileSAM's CPU default, preset fast: 8x8, issue 27)
    "points_per_batch": 16,    # bench: on CPU 16 beat 64 by ~25% (tensors > 32 MB page-fault)
    "pred_iou_thresh": 0.88,   # SAM automatic mask generator default
    "stability_thresh": 0.95,  # SAM automatic mask generator default (stability_score_thresh)
    "stability_offset": 1.0,   # SAM automatic mask generator default
    "mask_stride": 4,          # SAM: low-res logits, one cell per 4 px of the encoder input
    "skip_covered": 0,         # bench: skipping covered points lost boxes (0 = off)
    "refine_levels": 2,        # choice: with skip_covered, a half-density grid first
}


class PointGridSegmenter(Segmenter):
    """Automatic areas from a SAM-family model and a grid of point prompts."""

    default_conf: ClassVar[Mapping[str, Any]] = GRID_CONF
    input_side: ClassVar[int] = 1024
    pad_square: ClassVar[bool] = True

    def __init__(self, conf: Mapping[str, Any] | None = None, device: str | torch.device = "auto"):
        super().__init__(conf, device)
        self._generator: AreaGenerator | None = None

    def _check_conf(self, conf: Mapping[str, Any]) -> None:
        super()._check_conf(conf)
        ints = {"points_per_side": (1, 256), "points_per_batch": (1, 4096),
                "skip_covered": (0, 1000), "refine_levels": (1, 8)}
        for key, (lo, hi) in ints.items():
            v = conf[key]
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise ConfigError(f"{key} must be an integer in [{lo}, {hi}], got {v!r}", field=key)
        for key in ("pred_iou_thresh", "stability_thresh"):
            if not 0.0 <= conf[key] <= 1.0:
                raise ConfigError(f"{key} must be in [0, 1], got {conf[key]!r}", field=key)
        if conf["stability_offset"] <= 0:
            raise ConfigError("stability_offset must be > 0", field="stability_offset")
        if conf["mask_stride"] not in (4, 8, 16):
            raise ConfigError(f"mask_stride must be 4, 8 or 16, got {conf['mask_stride']!r}",
                              field="mask_stride")

    # ------------------------------------------------------------------ model
    def _load(self) -> torch.nn.Module:
        raise NotImplementedError

    def _encoder(self, sam: torch.nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
        return sam.image_encoder

    def _geometry(self) -> tuple[int, bool]:
        return self.input_side, self.pad_square

    def generator(self) -> AreaGenerator:
        """The area generator (loads the model on first use)."""
        if self._generator is None:
            c = self.conf
            sam = self._load()
            settings = GeneratorSettings(
                points_per_side=c["points_per_side"], points_per_batch=c["points_per_batch"],
                pred_iou_thresh=c["pred_iou_thresh"], stability_thresh=c["stability_thresh"],
                stability_offset=c["stability_offset"], mask_stride=c["mask_stride"],
                min_area=c["min_area"], box_nms_iou=c["box_nms_iou"],
                skip_covered=c["skip_covered"], refine_levels=c["refine_levels"],
                max_area_fraction=c["max_area_fraction"])
            side, pad = self._geometry()
            self._generator = self._accelerate(
                AreaGenerator(sam, settings, self._encoder(sam), side, pad))
        return self._generator

    def _accelerate(self, generator: AreaGenerator) -> AreaGenerator:
        """Hook: swap the generator's encoder or decoder for a faster runtime."""
        return generator

    def load(self) -> "PointGridSegmenter":
        self.generator()
        return self

    def _segment(self, image: np.ndarray) -> _Run:
        boxes, scores, stats = self.generator().generate(image)
        return _Run(boxes, scores, stats)
