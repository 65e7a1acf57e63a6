"""An automatic area generator built for boxes, on a SAM-family model.

Like SAM's automatic mask generator it prompts the model with a grid of points
and keeps the masks that the model rates well, but it is built for boxes:

- the encoder may run on a smaller, unpadded input (MobileSAM only);
- prompts are decoded in large batches by :class:`FastMaskDecoder`, whose
  prompt-independent work is done once per image;
- quality filtering (predicted IoU, stability) and the boxes work on the
  low-resolution mask logits: no upsampling to full size, no RLE;
- prompts come coarse to fine, and a point already covered by enough accepted
  masks is not decoded at all;
- each mask's 8-connected components give the boxes; small ones are dropped,
  then box NMS.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from .boxes import box_nms, component_boxes
from .decoder import FastMaskDecoder

__all__ = ["AreaGenerator", "GeneratorSettings", "point_grid", "coarse_to_fine"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GeneratorSettings:
    points_per_side: int
    points_per_batch: int
    pred_iou_thresh: float
    stability_thresh: float
    stability_offset: float
    mask_stride: int
    min_area: float
    box_nms_iou: float
    skip_covered: int
    refine_levels: int
    max_area_fraction: float = 1.0


def point_grid(n: int) -> np.ndarray:
    """``n x n`` points in [0, 1]^2, cell centres, row-major (as SAM's grid)."""
    offset = 1.0 / (2 * n)
    side = np.linspace(offset, 1 - offset, n)
    xs, ys = np.meshgrid(side, side)
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


def coarse_to_fine(n: int, levels: int) -> list[np.ndarray]:
    """Indices into :func:`point_grid` (n) in rounds: every 2^(levels-1)-th row and
    column first, then the points that halve the spacing, and so on."""
    idx = np.arange(n * n).reshape(n, n)
    done = np.zeros((n, n), dtype=bool)
    rounds = []
    for level in range(levels - 1, -1, -1):
        step = 2 ** level
        start = step // 2 if level else 0
        sel = np.zeros((n, n), dtype=bool)
        sel[start::step, start::step] = True
        sel &= ~done
        if level == 0:
            sel = ~done
        if sel.any():
            rounds.append(idx[sel])
            done |= sel
    return rounds


@dataclass
class _Collected:
    boxes: list = field(default_factory=list)
    scores: list = field(default_factory=list)
    n_prompts: int = 0
    n_masks: int = 0


class AreaGenerator:
    """Candidate boxes of an image from a SAM model and a point grid.

    ``encode`` maps a normalised ``(1, 3, H, W)`` input to its embedding; ``input_side``
    is the longer side of the encoder input in pixels (the image is resized to it);
    ``pad_square`` pads the input to a square (needed by the ViT encoders of SAM).
    """

    def __init__(self, sam: torch.nn.Module, settings: GeneratorSettings,
                 encode: Callable[[torch.Tensor], torch.Tensor], input_side: int,
                 pad_square: bool):
        self.sam = sam
        self.s = settings
        self.encode = encode
        self.input_side = int(input_side)
        self.pad_square = pad_square
        self.decoder = FastMaskDecoder(sam, settings.mask_stride)

    @property
    def device(self) -> torch.device:
        return self.sam.pixel_mean.device

    def _input(self, image: np.ndarray) -> tuple[torch.Tensor, float, tuple[int, int]]:
        h, w = image.shape[:2]
        scale = self.input_side / max(h, w)
        nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
        x = torch.as_tensor(image, device=self.device).permute(2, 0, 1)[None].float()
        if (nh, nw) != (h, w):
            x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False,
                              antialias=scale < 1)
        x = (x - self.sam.pixel_mean) / self.sam.pixel_std
        if self.pad_square:
            ph, pw = self.input_side, self.input_side
        else:
            ph, pw = -(-nh // 16) * 16, -(-nw // 16) * 16
        x = F.pad(x, (0, pw - nw, 0, ph - nh))
        return x, scale, (nh, nw)

    @torch.inference_mode()
    def generate(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """Boxes ``(N, 4)`` in pixels of ``image`` (RGB uint8), their scores (predicted
        IoU) and a few counts and timings (seconds) of the run."""
        s = self.s
        t0 = time.perf_counter()
        x, scale, (nh, nw) = self._input(image)
        embedding = self.encode(x)
        ctx = self.decoder.prepare(embedding, float(self.input_side))
        t1 = time.perf_counter()
        h, w = image.shape[:2]
        stride = s.mask_stride
        vh, vw = -(-nh // stride), -(-nw // stride)       # mask cells covering the image
        cell = (stride * w / nw, stride * h / nh)          # image pixels per mask cell
        grid = point_grid(s.points_per_side) * np.array([w, h])
        rounds = coarse_to_fine(s.points_per_side, s.refine_levels if s.skip_covered else 1)
        coverage = torch.zeros((vh, vw), dtype=torch.int16, device=self.device)
        out = _Collected()
        for r, idx in enumerate(rounds):
            pts = grid[idx]
            if r > 0 and s.skip_covered > 0:
                cx = np.clip((pts[:, 0] / cell[0]).astype(int), 0, vw - 1)
                cy = np.clip((pts[:, 1] / cell[1]).astype(int), 0, vh - 1)
                cov = coverage.cpu().numpy()[cy, cx]
                pts = pts[cov < s.skip_covered]
            for start in range(0, len(pts), s.points_per_batch):
                batch = pts[start:start + s.points_per_batch]
                self._decode_batch(ctx, batch * scale, (vh, vw), cell, coverage, out)
        t2 = time.perf_counter()
        boxes = np.concatenate(out.boxes) if out.boxes else np.zeros((0, 4))
        scores = np.concatenate(out.scores) if out.scores else np.zeros(0)
        if len(boxes):
            boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w)
            boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h)
            # a box of (nearly) the whole image only repeats the area graph's root
            area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
            small = area < s.max_area_fraction * w * h
            boxes, scores = boxes[small], scores[small]
            keep = box_nms(boxes, scores, s.box_nms_iou)
            boxes, scores = boxes[keep], scores[keep]
        stats = {"encoder_s": t1 - t0, "decoder_s": t2 - t1,
                 "post_s": time.perf_counter() - t2,
                 "prompts": out.n_prompts, "masks": out.n_masks}
        return boxes, scores, stats

    def _decode_batch(self, ctx, points: np.ndarray, valid: tuple[int, int],
                      cell: tuple[float, float], coverage: torch.Tensor, out: _Collected) -> None:
        s = self.s
        pts = self.decoder.points_tensor(points, self.device)
        keys, hyper, iou = self.decoder.decode_tokens(ctx, pts)
        out.n_prompts += len(points)
        # the IoU gate needs no mask: only prompts with a mask above it get their masks
        passed = iou > s.pred_iou_thresh                          # (B, 3)
        rows = passed.any(dim=1).nonzero().flatten()
        if not len(rows):
            return
        if len(rows) < len(passed):
            keys, hyper, iou, passed = keys[rows], hyper[rows], iou[rows], passed[rows]
        vh, vw = valid
        logits = self.decoder.masks(keys, hyper, ctx.grid)[:, :, :vh, :vw]
        keep = passed.flatten()
        logits, scores = logits.flatten(0, 1)[keep], iou.flatten()[keep]  # (M, vh, vw)
        if s.stability_thresh > 0:
            flat = logits.flatten(1)
            inter = (flat > s.stability_offset).sum(1).float()
            union = (flat > -s.stability_offset).sum(1).float()
            stab = torch.where(union > 0, inter / union.clamp(min=1), torch.zeros_like(union))
            stable = stab >= s.stability_thresh
            logits, scores = logits[stable], scores[stable]
        if not len(scores):
            return
        masks = logits > 0
        if s.skip_covered:
            coverage += masks.sum(0, dtype=torch.int16)
        masks_np = masks.cpu().numpy()
        scores_np = scores.float().cpu().numpy()
        for m, sc in zip(masks_np, scores_np):
            b = component_boxes(m, s.min_area, cell)
            if len(b):
                out.boxes.append(b)
                out.scores.append(np.full(len(b), float(sc)))
                out.n_masks += 1
