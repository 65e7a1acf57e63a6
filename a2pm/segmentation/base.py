"""The segmenter interface: an image in, candidate boxes with scores out.

Every segmenter works on the image resized to the segmentation size (640x480,
SPEC section 2) and returns boxes in pixels of the image as the caller sent it.
Settings follow the library's convention: a class-level ``default_conf``, named
presets, and the caller's overrides merged into a new read-only mapping.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import cv2
import numpy as np
import torch

from ..config import merge_conf
from ..device import resolve_device
from ..errors import ConfigError, InputError
from ..image_io import check_image, to_rgb

__all__ = ["Segmentation", "Segmenter", "COMMON_CONF"]

logger = logging.getLogger(__name__)

# Settings every segmenter has (each default with its source).
COMMON_CONF: Mapping[str, Any] = {
    "preset": None,            # choice: None picks one by device ("fast" on CPU, "quality" on GPU)
    "size": (640, 480),        # SPEC 2 / paper: "input images are resized to 640x480"
    "min_area": 900.0,         # SPEC 2 (reference code): components under 900 px^2 at 640x480 dropped
    "box_nms_iou": 0.7,        # SAM automatic mask generator default (box_nms_thresh)
    "max_area_fraction": 0.95,  # choice: a box of ~the whole image only repeats the graph's root
    "max_pixels": 50_000_000,  # choice: above 48 MP photos; bounds decode/resize memory (~150 MB RGB)
}


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Candidate areas of one image.

    ``boxes``: ``(N, 4)`` float64 ``x0, y0, x1, y1`` in pixels of the original image
    (x1/y1 exclusive), ``scores``: ``(N,)`` the model's predicted IoU of each box's
    mask, ``image_size``: ``(W, H)`` of the original image.
    """

    boxes: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self):
        boxes = np.array(self.boxes, dtype=np.float64).reshape(-1, 4)  # a copy: frozen
        scores = np.array(self.scores, dtype=np.float64).reshape(-1)
        if len(scores) != len(boxes):
            raise InputError(f"{len(boxes)} boxes but {len(scores)} scores", field="scores")
        boxes.setflags(write=False)
        scores.setflags(write=False)
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    def __len__(self) -> int:
        return len(self.boxes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Segmentation):
            return NotImplemented
        return (self.image_size == other.image_size and np.array_equal(self.boxes, other.boxes)
                and np.array_equal(self.scores, other.scores))

    __hash__ = None  # type: ignore[assignment]  # mutable-looking arrays: not hashable

    def to_dict(self) -> dict:
        return {"boxes": self.boxes.tolist(), "scores": self.scores.tolist(),
                "image_size": list(self.image_size)}


@dataclass
class _Run:
    boxes: np.ndarray
    scores: np.ndarray
    stats: dict = field(default_factory=dict)


class Segmenter:
    """Base class: validation, the resize protocol and settings; subclasses implement
    :meth:`_segment` on an RGB image already at the segmentation size."""

    name: ClassVar[str] = ""
    code_version: ClassVar[str] = "1"  # bump when the boxes for the same settings change
    default_conf: ClassVar[Mapping[str, Any]] = COMMON_CONF
    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {}

    def __init__(self, conf: Mapping[str, Any] | None = None, device: str | torch.device = "auto"):
        self.device = resolve_device(device)
        self.conf = self.resolve_conf(conf, self.device)
        self._check_conf(self.conf)

    # ------------------------------------------------------------------ settings
    @classmethod
    def resolve_conf(cls, conf: Mapping[str, Any] | None, device: torch.device,
                     ) -> Mapping[str, Any]:
        overrides = dict(conf or {})
        preset = overrides.get("preset")
        if preset is None and cls.presets:
            preset = "quality" if device.type == "cuda" and "quality" in cls.presets else "fast"
            if preset not in cls.presets:
                preset = next(iter(cls.presets))
        if preset is not None and preset not in cls.presets:
            allowed = ", ".join(cls.presets) or "none"
            raise ConfigError(f"unknown preset {preset!r} of {cls.name}; allowed: {allowed}",
                              field="preset")
        base = merge_conf(cls.default_conf, dict(cls.presets.get(preset, {})), cls.name)
        overrides["preset"] = preset
        return merge_conf(base, overrides, cls.name)

    def _check_conf(self, conf: Mapping[str, Any]) -> None:
        size = conf["size"]
        if (len(size) != 2 or any(not isinstance(v, int) or isinstance(v, bool) or v < 16
                                  for v in size)):
            raise ConfigError(f"size must be (width, height) in pixels >= 16, got {size!r}",
                              field="size")
        for key in ("min_area", "max_pixels"):
            if conf[key] < 0:
                raise ConfigError(f"{key} must be >= 0, got {conf[key]!r}", field=key)
        for key in ("box_nms_iou", "max_area_fraction"):
            if not 0.0 < conf[key] <= 1.0:
                raise ConfigError(f"{key} must be in (0, 1], got {conf[key]!r}", field=key)

    @property
    def settings(self) -> dict:
        """The resolved settings, as plain JSON-able values."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.conf.items()}

    @property
    def model_version(self) -> str:
        """Identifies the weights (overridden by model-backed segmenters)."""
        return "none"

    @property
    def version(self) -> str:
        """A string that changes whenever the same image could get other boxes:
        the code, the weights and the settings (for cache keys)."""
        digest = hashlib.sha256(json.dumps(self.settings, sort_keys=True).encode()).hexdigest()
        return f"{self.name}/{self.code_version}/{self.model_version}/{digest[:12]}"

    def cache_key(self, image: np.ndarray) -> str:
        """The content-addressed key of this segmenter's answer for ``image``
        (:func:`a2pm.cache.content_key` of the pixels, name, settings and version)."""
        from ..cache import content_key

        return content_key(np.asarray(image), self.name, self.settings, self.version)

    def describe(self) -> dict:
        return {"name": self.name, "version": self.version, "model": self.model_version,
                "device": str(self.device), "settings": self.settings}

    # ------------------------------------------------------------------ running
    def load(self) -> "Segmenter":
        """Load the model now (otherwise the first :meth:`segment` does); returns self."""
        return self

    def _prepare(self, image: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        image = check_image(image)
        h, w = image.shape[:2]
        limit = self.conf["max_pixels"]
        if limit and h * w > limit:
            raise InputError(f"image has {w}x{h} = {w * h} pixels, more than the limit of "
                             f"{limit} (setting max_pixels); downscale it first", field="image")
        tw, th = self.conf["size"]
        if (w, h) != (tw, th):
            interp = cv2.INTER_AREA if w * h > tw * th else cv2.INTER_LINEAR
            image = cv2.resize(image, (tw, th), interpolation=interp)
        return to_rgb(image), (w, h)

    def run(self, image: np.ndarray) -> tuple[Segmentation, dict]:
        """Segment ``image`` (uint8 HxW or HxWx3 RGB); also return counts and timings."""
        work, (w, h) = self._prepare(image)
        if int(work.max()) - int(work.min()) <= 1:  # a blank image has no areas
            run = _Run(np.zeros((0, 4)), np.zeros(0), {"blank": True})
        else:
            run = self._segment(work)
        tw, th = self.conf["size"]
        boxes = np.asarray(run.boxes, dtype=np.float64).reshape(-1, 4)
        boxes = boxes * np.array([w / tw, h / th, w / tw, h / th])
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w)
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h)
        return Segmentation(boxes, run.scores, (w, h)), run.stats

    def segment(self, image: np.ndarray) -> Segmentation:
        """Candidate boxes of ``image`` in its own pixels."""
        return self.run(image)[0]

    def _segment(self, image: np.ndarray) -> _Run:
        raise NotImplementedError
