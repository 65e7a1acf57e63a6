"""``a2pm eval`` (one matcher on one set or a folder of sets) and ``a2pm results``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from ..errors import ConfigError
from ..point_matchers import available_matchers, get_matcher
from .datasets import find_sets
from .report import pairs_table, summary_table
from .results_page import write_results_page
from .runner import AREA_METHODS, check_eval_args, evaluate_set, json_safe

__all__ = ["register", "write_json_atomic"]


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {value}")
    return value


def write_json_atomic(path: str | Path, document) -> None:
    """Write strict JSON (no NaN/Infinity) through a temporary file and a rename."""
    path = Path(path)
    text = json.dumps(json_safe(document), indent=1, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _matcher_conf(args) -> dict:
    return {"max_keypoints": args.max_keypoints} if args.max_keypoints else {}


def cmd_eval(args) -> int:
    check_eval_args(args.area, args.size)
    sets = find_sets(args.data)          # validates every manifest before any work
    if args.json:
        out = Path(args.json)
        if out.is_dir():
            raise ConfigError(f"--json {out} is a folder; give a file path", field="json")
    matcher = get_matcher(args.matcher, _matcher_conf(args), device=args.device)
    results = [evaluate_set(s, matcher, size=args.size, area=args.area,
                            progress=not args.no_progress) for s in sets]
    md = args.markdown
    for r in results:
        print(f"\n{'## ' if md else ''}{Path(r['data']).name} ({r['kind']}, {r['n_pairs']} pairs)\n")
        print(summary_table([r], markdown=md))
        print()
        print(pairs_table(r, markdown=md))
    if args.json:
        write_json_atomic(args.json, results[0] if len(results) == 1 else results)
    return 0


def cmd_results(args) -> int:
    sizes = args.size or [640]
    for s in sizes:
        check_eval_args("none", s)
    matchers = args.matchers or available_matchers()
    sets = find_sets(args.data)
    built = [get_matcher(m, device=args.device) for m in matchers]
    results = [evaluate_set(s, m, size=size, progress=not args.no_progress)
               for s in sets for size in sizes for m in built]
    write_results_page(args.out, results, command=" ".join(["a2pm", *sys.argv[2:]])
                       if args.command_line is None else args.command_line)
    print(f"wrote {args.out} ({len(results)} runs)")
    return 0


def register(commands, bench) -> None:
    p = commands.add_parser("eval", help="evaluate a point matcher on sets with ground truth")
    p.add_argument("--data", required=True, help="a set folder (with pairs.jsonl) or a folder of sets")
    p.add_argument("--matcher", required=True, choices=available_matchers())
    p.add_argument("--area", default="none", choices=AREA_METHODS)
    p.add_argument("--size", type=positive_int, default=640,
                   help="longer image side in pixels for the point matcher (default 640)")
    p.add_argument("--max-keypoints", type=positive_int, default=None,
                   help="override the matcher's keypoint budget")
    p.add_argument("--device", default="auto", help="auto (GPU when present), cpu or cuda[:N]")
    p.add_argument("--json", metavar="OUT", help="write the result document here (strict JSON)")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)

    r = commands.add_parser("results", help="regenerate the results page (every matcher, every set)")
    r.add_argument("--data", required=True)
    r.add_argument("--out", default="docs/results.md")
    r.add_argument("--matchers", nargs="+", choices=available_matchers())
    r.add_argument("--size", type=positive_int, nargs="+", help="sizes (default 640)")
    r.add_argument("--device", default="auto")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--command-line", default=None, help=argparse.SUPPRESS)
    r.set_defaults(func=cmd_results)
