"""Command line: ``a2pm areas IMAGE --viz out.png`` (``a2pm bench segment``: a2pm.bench.cli)."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2

from ..errors import ConfigError, InputError

__all__ = ["register"]

logger = logging.getLogger(__name__)


def _setting(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except ValueError:
        parsed = value
    return key.strip(), parsed


def register(commands, bench) -> None:
    a = commands.add_parser("areas", help="segment an image and build its area graph")
    a.add_argument("image", help="image file")
    a.add_argument("--viz", metavar="OUT.png", help="draw the graph's boxes, coloured by level")
    a.add_argument("--json", metavar="OUT", help="write the boxes and the graph as JSON")
    a.add_argument("--segmenter", default="mobilesam", help="mobilesam (default), sam or sam2")
    a.add_argument("--checkpoint", help="weights file (required for sam and sam2)")
    a.add_argument("--preset", help="a named set of settings (mobilesam: fast, balanced, quality)")
    a.add_argument("--set", dest="settings", action="append", type=_setting, default=[],
                   metavar="KEY=VALUE", help="a segmenter setting (repeatable)")
    a.add_argument("--cache", nargs="?", const="", metavar="DIR",
                   help="reuse segmentations from the content-addressed cache (default folder "
                        "when DIR is left out: $A2PM_CACHE_DIR or ~/.cache/a2pm)")
    a.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    a.set_defaults(func=_areas)


def _areas(args) -> int:
    from ..area_graph import AreaGraph
    from ..image_io import read_image
    from .registry import get_segmenter
    from .viz import draw_areas

    conf = dict(args.settings)
    if args.checkpoint:
        conf["checkpoint"] = args.checkpoint
    if args.preset:
        conf["preset"] = args.preset
    image = read_image(args.image)
    segmenter = get_segmenter(args.segmenter, conf, args.device)
    stats: dict = {}
    if args.cache is not None:
        from ..cache import Cache

        def compute():
            segmenter.load()
            seg, run_stats = segmenter.run(image)
            stats.update(run_stats)
            return seg

        with Cache(args.cache or None) as cache:
            start = time.perf_counter()
            seg, hit = cache.get_or_compute(segmenter.cache_key(image), compute)
            seconds = time.perf_counter() - start
        if hit:
            stats["cached"] = True
    else:
        segmenter.load()
        start = time.perf_counter()
        seg, stats = segmenter.run(image)
        seconds = time.perf_counter() - start
    graph = AreaGraph.build(seg.boxes, seg.image_size)
    counts = {lv: len(graph.nodes_at_level(lv)) for lv in range(len(graph.levels))}
    print(f"{args.image}: {seg.image_size[0]}x{seg.image_size[1]}, {len(seg)} boxes "
          f"({segmenter.name}, {seconds:.2f} s{', cached' if stats.get('cached') else ''}) -> "
          f"{len(graph) - 1} nodes + root; "
          + ", ".join(f"L{lv} {n}" for lv, n in counts.items())
          + f"; {len(graph.inclusion)} inclusion, {len(graph.adjacency)} adjacency edges")
    if args.json:
        from ..atomic import write_json_atomic
        write_json_atomic(args.json, {"segmentation": seg.to_dict(),
                                      "segmenter": segmenter.describe(),
                                      "graph": graph.to_dict()})
    if args.viz:
        out = Path(args.viz)
        if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".webp", ".bmp"):
            raise ConfigError(f"--viz: cannot write {out.suffix or 'an extension-less'} files; "
                              "use .png or .jpg", field="viz")
        facts = [f"{segmenter.name} ({segmenter.conf.get('preset')}) {seconds:.2f} s"
                 + (" (cached)" if stats.get("cached") else ""), f"boxes {len(seg)}"]
        if "prompts" in stats:
            facts.append(f"prompts {stats['prompts']}  masks kept {stats.get('masks', 0)}")
        picture = draw_areas(image, graph, title=Path(args.image).name, facts=facts)
        out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            raise InputError(f"--viz: cannot write {out}", field="viz")
        print(f"wrote {out}")
    return 0
