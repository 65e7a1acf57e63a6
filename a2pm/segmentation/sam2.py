"""SAM2 from a checkpoint file the user names.

No SAM2 weights ship in a package: ``checkpoint`` is required, and ``config``
names the architecture (a variant such as "hiera_t" or "2.1_hiera_l", or a hydra
YAML file).  The masks come from SAM2's own automatic mask generator (its decoder
differs from SAM's), on the 640x480 image; the boxes from the same
8-connected-component rule as the other segmenters.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Mapping

import numpy as np
import torch

from ..errors import ConfigError, ModelError
from .base import COMMON_CONF, Segmenter, _Run
from .boxes import box_nms, component_boxes
from .models import checkpoint_version, load_sam2, model_package

__all__ = ["Sam2Segmenter"]


class Sam2Segmenter(Segmenter):
    name = "sam2"
    default_conf: ClassVar[Mapping[str, Any]] = {
        **COMMON_CONF,
        "checkpoint": None,        # required: no SAM2 weights ship in a package
        "config": "hiera_l",       # choice: the model SAM2's generator defaults are tuned for
        "points_per_side": 32,     # paper: a 32x32 point grid
        "points_per_batch": 64,    # SAM2 automatic mask generator default
        "pred_iou_thresh": 0.8,    # SAM2 automatic mask generator default
        "stability_thresh": 0.95,  # SAM2 automatic mask generator default
        "stability_offset": 1.0,   # SAM2 automatic mask generator default
    }
    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {
        "quality": {},
        "fast": {"points_per_side": 16},
    }

    def _check_conf(self, conf: Mapping[str, Any]) -> None:
        super()._check_conf(conf)
        if not conf["checkpoint"]:
            raise ModelError("the sam2 segmenter needs a checkpoint file: set 'checkpoint' to a "
                             "SAM2 checkpoint (e.g. sam2_hiera_large.pt) and 'config' to its "
                             "variant or YAML file")
        v = conf["points_per_side"]
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 256:
            raise ConfigError(f"points_per_side must be an integer in [1, 256], got {v!r}",
                              field="points_per_side")
        for key in ("pred_iou_thresh", "stability_thresh"):
            if not 0.0 <= conf[key] <= 1.0:
                raise ConfigError(f"{key} must be in [0, 1], got {conf[key]!r}", field=key)
        self._mask_generator = None

    @property
    def model_version(self) -> str:
        return checkpoint_version(Path(str(self.conf["config"])).name, self.conf["checkpoint"])

    def _generator(self):
        if self._mask_generator is None:
            c = self.conf
            model = load_sam2(c["config"], c["checkpoint"], self.device)
            code = model_package("sam2")
            from importlib import import_module

            amg = import_module(code.__name__ + ".automatic_mask_generator")
            self._mask_generator = amg.SAM2AutomaticMaskGenerator(
                model, points_per_side=c["points_per_side"],
                points_per_batch=c["points_per_batch"], pred_iou_thresh=c["pred_iou_thresh"],
                stability_score_thresh=c["stability_thresh"],
                stability_score_offset=c["stability_offset"], box_nms_thresh=c["box_nms_iou"])
        return self._mask_generator

    def load(self) -> "Sam2Segmenter":
        self._generator()
        return self

    def _segment(self, image: np.ndarray) -> _Run:
        generator = self._generator()
        with torch.inference_mode():
            records = generator.generate(image)
        boxes, scores = [], []
        h, w = image.shape[:2]
        for rec in records:
            b = component_boxes(rec["segmentation"], self.conf["min_area"])
            boxes.append(b)
            scores.append(np.full(len(b), float(rec["predicted_iou"])))
        boxes = np.concatenate(boxes) if boxes else np.zeros((0, 4))
        scores = np.concatenate(scores) if scores else np.zeros(0)
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        small = area < self.conf["max_area_fraction"] * w * h
        boxes, scores = boxes[small], scores[small]
        keep = box_nms(boxes, scores, self.conf["box_nms_iou"])
        return _Run(boxes[keep], scores[keep], {"masks": len(records)})
