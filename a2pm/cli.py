"""The ``a2pm`` command line: one sub-command module per room of the library.

Each module in ``COMMAND_MODULES`` exposes ``register(commands, bench)``, adding
its sub-commands to the top-level and to the ``a2pm bench`` sub-parsers.  Errors
of the library end the command with a one-line message and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from . import allocator
from .errors import A2PMError

__all__ = ["main", "build_parser"]

COMMAND_MODULES = (
    "a2pm.match_cli",  # a2pm match IMAGE0 IMAGE1 --viz out.png --json out.json (one pair)
    "a2pm.eval.cli",
    "a2pm.bench.cli",  # a2pm bench match, segment, pairs (the library's benchmarks)
    "a2pm.segmentation.cli",
    "a2pm.sfm.cli",  # a2pm match-pairs, a2pm sfm
    "a2pm.localize.cli",  # a2pm map ..., a2pm localize, a2pm bench localize / retrieval
    "service.cli",  # a2pm serve (the FastAPI app lives outside the library)
    "service.bench.cli",  # a2pm bench service, overload, soak (the service's benchmarks)
)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        self.exit(2, f"a2pm: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="a2pm", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    bench_parser = commands.add_parser("bench", help="speed benchmarks")
    bench = bench_parser.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(commands, bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    # OpenMP threads that spin while waiting collapse torch's speed as soon as another
    # process holds a core (measured: MobileSAM 20 s instead of 1.7 s per image); it must
    # be set before torch is imported, which building the parser does.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    allocator.tune()  # before any model: large tensors without a page fault each
    args = build_parser().parse_args(argv)
    import cv2  # OpenCV warns on stderr about every broken image; our errors say it in one line
    cv2.setLogLevel(2 if not args.verbose else 3)  # 2 = errors only, 3 = warnings
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except A2PMError as exc:
        print(f"a2pm: error: {exc.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("a2pm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
