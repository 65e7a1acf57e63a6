"""Segmenters by name."""

from __future__ import annotations

from typing import Any, Mapping

import torch

from ..errors import ConfigError
from .base import Segmenter
from .mobilesam import MobileSamSegmenter
from .sam import SamSegmenter
from .sam2 import Sam2Segmenter

__all__ = ["SEGMENTERS", "get_segmenter"]

SEGMENTERS: Mapping[str, type[Segmenter]] = {
    "mobilesam": MobileSamSegmenter,
    "sam": SamSegmenter,
    "sam2": Sam2Segmenter,
}


def get_segmenter(name: str = "mobilesam", conf: Mapping[str, Any] | None = None,
                  device: str | torch.device = "auto") -> Segmenter:
    """A segmenter by name, with settings ``conf`` (a preset and/or overrides).

    Models load lazily, once per process, on the first :meth:`Segmenter.segment`.
    """
    cls = SEGMENTERS.get(name)
    if cls is None:
        raise ConfigError(f"unknown segmenter {name!r}; allowed: {', '.join(SEGMENTERS)}",
                          field="segmenter")
    return cls(conf, device)
