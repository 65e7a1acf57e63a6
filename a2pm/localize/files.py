"""Step 4: the files of ``a2pm localize``: the query list and hloc's results file.

Queries: a folder (every image below it, names relative to it) or a list file: one query
a line, its path relative to the list's folder (or absolute), optionally followed by its
camera as hloc's ``queries_with_intrinsics.txt`` writes it, COLMAP's convention::

    name PINHOLE W H fx fy cx cy
    name SIMPLE_PINHOLE W H f cx cy

Results (hloc's format, ``name qw qx qy qz tx ty tz``: cam_from_world): one line per
localized query, appended and flushed as each query finishes; a run that is started
again reads the file first and skips the names already in it (a last line cut short by a
killed run is dropped).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError

__all__ = ["Query", "read_queries", "read_results", "ResultsWriter", "format_result"]


class Query:
    """One query: ``name`` (as written to the results), ``path``, ``K`` (or None)."""

    __slots__ = ("name", "path", "K")

    def __init__(self, name: str, path: Path, K: np.ndarray | None = None):
        self.name, self.path, self.K = name, path, K

    def __repr__(self) -> str:
        return f"Query({self.name!r})"


def _camera_K(tokens: list[str], where: str) -> np.ndarray:
    model = tokens[0]
    try:
        values = [float(v) for v in tokens[3:]]
    except ValueError:
        raise InputError(f"{where}: camera parameters must be numbers", field="queries") from None
    if model == "PINHOLE" and len(values) == 4:
        fx, fy, cx, cy = values
    elif model == "SIMPLE_PINHOLE" and len(values) == 3:
        fx, cx, cy = values
        fy = fx
    else:
        raise InputError(f"{where}: camera {model} with {len(values)} parameters; allowed: "
                         "PINHOLE W H fx fy cx cy, SIMPLE_PINHOLE W H f cx cy", field="queries")
    # COLMAP's principal point has the top-left pixel's corner at (0, 0); ours its centre
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]], np.float64)


def read_queries(queries: str | os.PathLike, subset: str = "all") -> list[Query]:
    """The queries of a folder or a list file (see the module's docstring)."""
    from ..sfm.pairs import list_images
    from .maps import select_subset
    path = Path(queries)
    if path.is_dir():
        names = select_subset(list_images(path), subset)
        return [Query(n, path / n) for n in names]
    if not path.is_file():
        raise InputError(f"--queries: no such folder or list file: {path}", field="queries")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--queries: cannot read {path}: {exc}", field="queries") from None
    out = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        where = f"{path} line {number}"
        K = _camera_K(tokens[1:], where) if len(tokens) > 1 else None
        p = Path(tokens[0])
        full = p if p.is_absolute() else path.parent / p
        if not full.is_file():
            raise InputError(f"{where}: no such image: {full}", field="queries")
        out.append(Query(tokens[0], full, K))
    if not out:
        raise InputError(f"--queries: {path} lists no query", field="queries")
    names = {q.name for q in out}
    if len(names) != len(out):
        raise InputError(f"--queries: {path} lists a query twice", field="queries")
    keep = set(select_subset([q.name for q in out], subset))
    return [q for q in out if q.name in keep]


def format_result(name: str, result: dict) -> str:
    """One results line: ``name qw qx qy qz tx ty tz``."""
    if any(c.isspace() for c in name):
        raise InputError(f"query name {name!r} has a space; hloc's results file cannot hold it",
                         field="queries")
    pose = result["cam_from_world"]
    return " ".join([name, *(f"{v:.10g}" for v in pose["qvec"]),
                     *(f"{v:.10g}" for v in pose["t"])])


def read_results(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """An hloc results file: name -> (qvec w x y z, t).  Complete lines only."""
    out = {}
    path = Path(path)
    if not path.is_file():
        return out
    text = path.read_text(encoding="utf-8")
    for line in _complete_lines(text):
        parts = line.split()
        if len(parts) != 8:
            continue
        try:
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            continue
        out[parts[0]] = (values[:4], values[4:])
    return out


def _complete_lines(text: str) -> Iterator[str]:
    lines = text.split("\n")
    for line in lines[:-1]:  # the last piece has no newline: cut short, or empty
        if line.strip() and not line.startswith("#"):
            yield line


class ResultsWriter:
    """Appends results lines to ``path``; ``done`` holds the names already there."""

    def __init__(self, path: str | os.PathLike):
        from ..atomic import write_text_atomic
        self.path = Path(path)
        if self.path.exists() and not self.path.is_file():
            raise InputError(f"--out: {self.path} is not a file", field="out")
        text = self.path.read_text(encoding="utf-8") if self.path.is_file() else ""
        kept = [line for line in _complete_lines(text) if len(line.split()) == 8]
        self.done = {line.split()[0] for line in kept}
        if text and text != "".join(f"{line}\n" for line in kept):
            write_text_atomic(self.path, "".join(f"{line}\n" for line in kept))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8")

    def write(self, name: str, result: dict) -> None:
        self._f.write(format_result(name, result) + "\n")
        self._f.flush()
        self.done.add(name)

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
