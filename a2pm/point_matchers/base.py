"""The point-matcher interface: two images in, matched keypoints out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
import torch

from ..config import merge_conf
from ..device import resolve_device
from ..image_io import check_image

__all__ = ["Matches", "PointMatcher"]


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

    def top(self, n: int | None) -> "Matches":
        """The ``n`` most confident matches (all of them when ``n`` is None)."""
        if n is None or len(self) <= n:
            return self
        order = np.argsort(-self.confidence, kind="stable")[:n]
        return self.select(np.sort(order))


class PointMatcher:
    """Base class of the point-matcher adapters.

    Subclasses set ``name``, ``default_conf`` and implement ``_match``.  The
    configuration is merged once at construction and never mutated.  Models
    are loaded through :mod:`a2pm.point_matchers._models`, once per process.
    """

    name: ClassVar[str] = ""
    default_conf: ClassVar[Mapping[str, Any]] = {}
    #: whether ``match_batch`` runs a batch through the network at once
    batched: ClassVar[bool] = False

    def __init__(self, conf: Mapping[str, Any] | None = None, device: str | torch.device = "auto"):
        self.conf = merge_conf(self.default_conf, conf, owner=f"matcher '{self.name}'")
        self.device = resolve_device(device)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """Match two uint8 images (HxW gray or HxWx3 RGB)."""
        image0 = check_image(image0, "image0")
        image1 = check_image(image1, "image1")
        with torch.inference_mode():
            return self._match(image0, image1).inside(image0.shape, image1.shape)

    def match_batch(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[Matches]:
        """Match several pairs; adapters that accept batches override this."""
        return [self.match(a, b) for a, b in pairs]

    def _match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"name": self.name, "conf": dict(self.conf), "device": str(self.device)}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({dict(self.conf)})"


def image_to_tensor(image: np.ndarray, device: torch.device, gray: bool = False) -> torch.Tensor:
    """uint8 HxW / HxWx3 -> float 1xCxHxW in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    t = t[None, None] if t.ndim == 2 else t.permute(2, 0, 1)[None]
    t = t.float() / 255.0
    if gray and t.shape[1] == 3:
        t = t.mean(dim=1, keepdim=True)
    return t
