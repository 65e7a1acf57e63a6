"""``a2pm bench segment``: our area generator against the stock one, on real images.

Every image is segmented with the default settings and, in the same run, with
the stock automatic mask generator of the same package at a 16x16 grid (the
reference; its boxes and timings can be kept in a cache file between runs).
Reported: seconds per image for both, the speed-up, and the recall of the
reference's boxes by ours (IoU >= 0.7), plus a table of a few other settings
(time against recall) so that the default stays an informed choice.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np
import torch

from ..device import resolve_device
from ..errors import DataError
from ..image_io import read_image, to_rgb
from ..segmentation.boxes import box_iou
from ..segmentation.mobilesam import MobileSamSegmenter
from ..segmentation.models import load_mobilesam
from .segment_reference import ReferenceCache, stock_boxes

__all__ = ["find_images", "run_segment_bench", "format_report", "reference_key", "frame_image",
           "VARIANTS", "REFERENCE_GRID", "variant_conf"]

logger = logging.getLogger(__name__)

REFERENCE_GRID = 16  # the reference: the stock generator at a 16x16 grid
RECALL_IOU = 0.7
_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}

# Settings tried against the default (overrides of it; a row naming a preset runs that preset
# as it is), for the table.  A row that resolves to the default's settings is left out.
VARIANTS: Sequence[tuple[str, Mapping[str, Any]]] = (
    ("preset balanced (before issue 27)", {"preset": "balanced"}),
    ("grid 6x6", {"points_per_side": 6}),
    ("grid 8x8", {"points_per_side": 8}),
    ("grid 12x12", {"points_per_side": 12}),
    ("grid 16x16", {"points_per_side": 16}),
    ("grid 24x24", {"points_per_side": 24}),
    ("grid 32x32 (paper)", {"points_per_side": 32}),
    ("skip points covered by >= 1 mask", {"skip_covered": 1}),
    ("skip points covered by >= 3 masks", {"skip_covered": 3}),
    ("mask stride 4 px", {"mask_stride": 4}),
    ("mask stride 16 px", {"mask_stride": 16}),
    ("stock thresholds (IoU .88, stab .95)", {"pred_iou_thresh": 0.88, "stability_thresh": 0.95}),
    ("stability .90", {"stability_thresh": 0.90}),
    ("encoder 512 px", {"encoder_side": 512}),
    ("encoder 768 px", {"encoder_side": 768}),
    ("encoder 640 padded to a square", {"pad_square": True}),
    ("stock geometry (1024 padded, stride 4)", {"encoder_side": 1024, "pad_square": True,
                                                "mask_stride": 4}),
    ("decoder on ONNX Runtime (runtime onnx)", {"runtime": "onnx"}),
    ("encoder on torch (runtime torch)", {"runtime": "torch"}),
)


def variant_conf(default: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict:
    """The settings of a table row: a preset as it is, else the default's with ``overrides``."""
    return dict(overrides) if "preset" in overrides else {**default, **overrides}


def find_images(data: str | Path) -> list[Path]:
    """The distinct images of a data folder: those its ``pairs.jsonl`` names, else the
    image files in it (or in its ``color``/``images`` sub-folder)."""
    data = Path(data)
    if not data.is_dir():
        raise DataError(f"no such data folder: {data}", field="data")
    pairs = data / "pairs.jsonl"
    paths: list[Path] = []
    if pairs.is_file():
        for n, line in enumerate(pairs.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                names = [row["image0"], row["image1"]]
            except (ValueError, KeyError, TypeError) as exc:
                raise DataError(f"{pairs}:{n}: not a pair record ({exc})", field="data") from exc
            for name in names:
                p = (data / name).resolve()
                if p not in paths:
                    paths.append(p)
    else:
        for folder in (data, data / "color", data / "images"):
            if folder.is_dir():
                paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in _EXTS)
                if paths:
                    break
    if not paths:
        raise DataError(f"no images found in {data}", field="data")
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DataError(f"image listed but missing: {missing[0]}", field="data")
    return sorted(paths)


def frame_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` as the segmenters see it: RGB at the segmentation size."""
    h, w = image.shape[:2]
    if (w, h) != tuple(size):
        interp = cv2.INTER_AREA if w * h > size[0] * size[1] else cv2.INTER_LINEAR
        image = cv2.resize(image, tuple(size), interpolation=interp)
    return to_rgb(image)


def _to_frame(boxes: np.ndarray, image_size: tuple[int, int], size: tuple[int, int]):
    sx, sy = size[0] / image_size[0], size[1] / image_size[1]
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4) * np.array([sx, sy, sx, sy])


def _matched(reference: np.ndarray, found: np.ndarray) -> np.ndarray:
    if len(reference) == 0:
        return np.zeros(0, dtype=bool)
    if len(found) == 0:
        return np.zeros(len(reference), dtype=bool)
    return box_iou(reference, found).max(axis=1) >= RECALL_IOU


def _timed(segmenter: MobileSamSegmenter, image: np.ndarray):
    wall, cpu = time.perf_counter(), time.process_time()
    seg, stats = segmenter.run(image)
    return seg, stats, time.perf_counter() - wall, time.process_time() - cpu


def _measure(segmenter: MobileSamSegmenter, images: Sequence[np.ndarray],
             references: Sequence[np.ndarray], size: tuple[int, int],
             done: Sequence[tuple] | None = None) -> dict:
    """Figures of ``segmenter`` on ``images``; ``done`` holds runs already made."""
    seconds, cpus, matched, large, n_boxes, prompts = [], [], [], [], [], []
    for i, (image, ref) in enumerate(zip(images, references)):
        seg, stats, wall, cpu = done[i] if done else _timed(segmenter, image)
        seconds.append(wall)
        cpus.append(cpu)
        m = _matched(ref, _to_frame(seg.boxes, seg.image_size, size))
        matched.append(m)
        area = (ref[:, 2] - ref[:, 0]) * (ref[:, 3] - ref[:, 1])
        large.append(m[area >= 80 ** 2])
        n_boxes.append(len(seg))
        prompts.append(stats.get("prompts", 0))
    allm = np.concatenate(matched) if matched else np.zeros(0, bool)
    big = np.concatenate(large) if large else np.zeros(0, bool)
    return {
        "seconds_per_image": float(np.mean(seconds)),
        "cpu_seconds_per_image": float(np.mean(cpus)),
        "box_recall": float(allm.mean()) if len(allm) else 1.0,
        "box_recall_large": float(big.mean()) if len(big) else 1.0,
        "boxes_per_image": float(np.mean(n_boxes)),
        "prompts_per_image": float(np.mean(prompts)),
    }


def reference_key(frame: np.ndarray, segmenter: MobileSamSegmenter) -> str:
    """The reference cache's key of a segmentation-frame image."""
    settings = {"points_per_side": REFERENCE_GRID, "min_area": segmenter.conf["min_area"],
                "nms_iou": segmenter.conf["box_nms_iou"], "size": list(segmenter.conf["size"]),
                "device": segmenter.device.type, "model": segmenter.model_version}
    return ReferenceCache.key(frame, settings)


def run_segment_bench(data: str | Path, limit: int | None = None,
                      reference_cache: str | Path | None = None, table: bool = True,
                      device: str = "auto", conf: Mapping[str, Any] | None = None,
                      progress: Callable[[str], None] | None = None) -> dict:
    """Run the benchmark and return its figures (see :func:`format_report`).

    ``conf`` overrides the default settings of ours (the reference is fixed)."""
    say = progress or (lambda msg: logger.info("%s", msg))
    dev = resolve_device(device)
    paths = find_images(data)
    if limit is not None:
        paths = paths[:max(1, int(limit))]
    ours = MobileSamSegmenter(conf, dev)
    size = tuple(ours.conf["size"])
    originals = [read_image(p) for p in paths]
    frames = [frame_image(im, size) for im in originals]

    model = load_mobilesam(dev)
    cache = ReferenceCache(reference_cache)
    # warm-up (first-call allocations, lazy loading), not timed
    ours.run(originals[0])
    references, stock_seconds, stock_cpu, cached, runs = [], [], [], 0, []
    for path, image, frame in zip(paths, originals, frames):
        key = reference_key(frame, ours)
        hit = cache.get(key)
        if hit is None:
            say(f"stock generator ({REFERENCE_GRID}x{REFERENCE_GRID}) on {path.name} ...")
            cpu = time.process_time()
            boxes, seconds = stock_boxes(model, frame, REFERENCE_GRID, ours.conf["min_area"],
                                         ours.conf["box_nms_iou"])
            cpu = time.process_time() - cpu
            cache.put(key, boxes, seconds, cpu)
        else:
            boxes, seconds, cpu = hit
            cached += 1
        # ours right after the stock run on the same image: both under the same load
        runs.append(_timed(ours, image))
        say(f"  {path.name}: stock {len(boxes)} boxes, {seconds:.1f} s; "
            f"ours {len(runs[-1][0])} boxes, {runs[-1][2]:.2f} s")
        references.append(boxes)
        stock_seconds.append(seconds)
        stock_cpu.append(cpu)
    result = _measure(ours, originals, references, size, runs)
    say(f"default: {result['seconds_per_image']:.2f} s/image, recall {result['box_recall']:.3f}")
    stock = float(np.mean(stock_seconds))
    report = {
        "seconds_per_image": result["seconds_per_image"],
        "stock_seconds_per_image": stock,
        "speedup": stock / result["seconds_per_image"] if result["seconds_per_image"] else 0.0,
        "cpu_seconds_per_image": result["cpu_seconds_per_image"],
        "stock_cpu_seconds_per_image": float(np.mean(stock_cpu)) if stock_cpu else 0.0,
        "box_recall": result["box_recall"],
        "grid": ours.conf["points_per_side"],
        "n_images": len(paths),
        "box_recall_large": result["box_recall_large"],
        "boxes_per_image": result["boxes_per_image"],
        "stock_boxes_per_image": float(np.mean([len(r) for r in references])),
        "stock_grid": REFERENCE_GRID,
        "stock_from_cache": cached,
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""),
        "device": str(dev),
        "settings": ours.settings,
        "table": [],
    }
    if table:
        rows = [{"setting": f"default ({ours.conf['preset']})", **result}]
        for label, overrides in VARIANTS:
            seg = MobileSamSegmenter(variant_conf(ours.settings, overrides), dev)
            if seg.settings == ours.settings:
                continue
            row = {"setting": label, **_measure(seg, originals, references, size)}
            say(f"{label}: {row['seconds_per_image']:.2f} s/image, recall {row['box_recall']:.3f}")
            rows.append(row)
        report["table"] = rows
    return report


def _ratio(a: float, b: float) -> float:
    return a / b if b else 0.0


def format_report(report: Mapping[str, Any]) -> str:
    lines = [
        f"a2pm bench segment: {report['n_images']} images, device {report['device']}",
        f"  ours (grid {report['grid']}x{report['grid']}, preset {report['settings']['preset']}): "
        f"{report['seconds_per_image']:.2f} s/image, {report['boxes_per_image']:.1f} boxes/image",
        f"  stock (grid {report['stock_grid']}x{report['stock_grid']}): "
        f"{report['stock_seconds_per_image']:.2f} s/image, "
        f"{report['stock_boxes_per_image']:.1f} boxes/image"
        + (f"  [{report['stock_from_cache']} of {report['n_images']} timings from the reference "
           "cache]" if report["stock_from_cache"] else ""),
        f"  cpu time: ours {report['cpu_seconds_per_image']:.2f} s/image, stock "
        f"{report['stock_cpu_seconds_per_image']:.2f} s/image ({report['torch_threads']} torch "
        f"threads, OMP_WAIT_POLICY={report['omp_wait_policy'] or 'unset'})",
        f"  speed-up {report['speedup']:.1f}x wall, "
        f"{_ratio(report['stock_cpu_seconds_per_image'], report['cpu_seconds_per_image']):.1f}x "
        f"cpu; box recall {report['box_recall']:.3f} "
        f"(IoU >= {RECALL_IOU}; boxes >= 80^2: {report['box_recall_large']:.3f})",
    ]
    if report.get("table"):
        lines.append("")
        lines.append(f"  {'setting (changes to the default)':40s} {'s/image':>8s} "
                     f"{'x dflt':>6s} {'cpu s':>6s} {'speedup':>8s} {'recall':>7s} {'>=80^2':>7s} "
                     f"{'boxes':>6s} {'prompts':>8s}")
        stock_cpu = report["stock_cpu_seconds_per_image"]
        base = report["table"][0]["seconds_per_image"]
        for row in report["table"]:
            lines.append(f"  {row['setting'][:40]:40s} {row['seconds_per_image']:8.2f} "
                         f"{_ratio(row['seconds_per_image'], base):6.2f} "
                         f"{row['cpu_seconds_per_image']:6.2f} "
                         f"{_ratio(stock_cpu, row['cpu_seconds_per_image']):7.1f}x "
                         f"{row['box_recall']:7.3f} {row['box_recall_large']:7.3f} "
                         f"{row['boxes_per_image']:6.1f} {row['prompts_per_image']:8.0f}")
        lines.append("  (x dflt: wall time / the default's, both in this run; speedup: stock cpu time "
                     "/ cpu time, less sensitive than wall time to other load on the machine)")
    return "\n".join(lines)
