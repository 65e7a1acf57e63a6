"""Evaluation sets: ``pairs.jsonl`` manifests of image pairs with ground truth.

A set is a folder holding a ``pairs.jsonl`` manifest, one JSON object a line,
image paths relative to that folder (see ``../shared/data/README.md``).  The
manifest is validated completely before anything runs, so a bad set fails at
once with a message naming the file, the line and the field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import DataError, InputError
from ..geometry import check_intrinsics

__all__ = ["Pair", "EvalSet", "KINDS", "load_set", "find_sets"]

#: each kind and the fields its rows must hold
KINDS = {
    "pose": ("K0", "K1", "T_0to1"),
    "rectified": ("K0", "K1", "T_0to1"),
    "homography": ("H_0to1",),
    "fundamental": ("points0", "points1"),
}
MANIFEST = "pairs.jsonl"


@dataclass(frozen=True)
class Pair:
    id: str
    kind: str
    image0: Path
    image1: Path
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None
    H_0to1: np.ndarray | None = None
    points0: np.ndarray | None = None
    points1: np.ndarray | None = None
    depth0: Path | None = None
    depth1: Path | None = None
    depth_scale: float | None = None

    @property
    def source(self) -> str:
        """The sub-collection a pair comes from: its id up to the first underscore."""
        return self.id.split("_", 1)[0]


@dataclass(frozen=True)
class EvalSet:
    name: str
    root: Path
    kind: str
    pairs: tuple[Pair, ...] = field(default_factory=tuple)

    @property
    def has_depth(self) -> bool:
        return all(p.depth0 is not None for p in self.pairs)


def _matrix(row: dict, key: str, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(row[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: '{key}' must be a {shape[0]}x{shape[1]} matrix of numbers",
                        field=key) from None
    if m.shape != shape or not np.isfinite(m).all():
        raise DataError(f"{where}: '{key}' must be a finite {shape[0]}x{shape[1]} matrix, "
                        f"got shape {m.shape}", field=key)
    return m


def _points(row: dict, key: str, where: str) -> np.ndarray:
    try:
        p = np.asarray(row[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: '{key}' must be a list of [x, y] points", field=key) from None
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise DataError(f"{where}: '{key}' must be a non-empty list of [x, y] points", field=key)
    return p


def _file(root: Path, row: dict, key: str, where: str) -> Path:
    value = row.get(key)
    if not isinstance(value, str) or not value:
        raise DataError(f"{where}: '{key}' must be a file path relative to {root}", field=key)
    path = root / value
    if not path.is_file():
        raise DataError(f"{where}: '{key}' names a missing file: {path}", field=key)
    if not cv2.haveImageReader(str(path)):
        raise DataError(f"{where}: '{key}' is not an image OpenCV can decode: {path}", field=key)
    return path


def _parse_row(root: Path, row, where: str) -> Pair:
    if not isinstance(row, dict):
        raise DataError(f"{where}: each line must be a JSON object")
    kind = row.get("kind")
    if kind not in KINDS:
        raise DataError(f"{where}: unknown kind {kind!r}; allowed: {', '.join(KINDS)}", field="kind")
    missing = [k for k in ("id", "image0", "image1", *KINDS[kind]) if k not in row]
    if missing:
        raise DataError(f"{where}: missing field(s) {', '.join(missing)} for kind '{kind}'",
                        field=missing[0])
    args: dict = {"id": str(row["id"]), "kind": kind,
                  "image0": _file(root, row, "image0", where), "image1": _file(root, row, "image1", where)}
    if kind in ("pose", "rectified"):
        for key in ("K0", "K1"):
            args[key] = _matrix(row, key, (3, 3), where)
            try:
                check_intrinsics(args[key], key)
            except InputError as exc:
                raise DataError(f"{where}: {exc.message}", field=key) from None
        args["T_0to1"] = _matrix(row, "T_0to1", (4, 4), where)
    if kind == "homography":
        args["H_0to1"] = _matrix(row, "H_0to1", (3, 3), where)
    if "points0" in row or kind == "fundamental":
        args["points0"] = _points(row, "points0", where)
        args["points1"] = _points(row, "points1", where)
        if len(args["points0"]) != len(args["points1"]):
            raise DataError(f"{where}: points0 and points1 differ in length", field="points1")
    if "depth0" in row:
        args["depth0"] = _file(root, row, "depth0", where)
        args["depth1"] = _file(root, row, "depth1", where)
        scale = row.get("depth_scale")
        if not isinstance(scale, (int, float)) or scale <= 0:
            raise DataError(f"{where}: 'depth_scale' must be a positive number", field="depth_scale")
        args["depth_scale"] = float(scale)
    return Pair(**args)


def load_set(folder: str | Path) -> EvalSet:
    """Read and validate the manifest of one set."""
    root = Path(folder)
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise DataError(f"no {MANIFEST} in {root}: a set is a folder with a {MANIFEST} manifest",
                        field="data")
    pairs = []
    try:
        lines = manifest.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {manifest}: {exc}", field="data") from None
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{manifest} line {n}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{where}: not valid JSON ({exc.msg})") from None
        pairs.append(_parse_row(root, row, where))
    if not pairs:
        raise DataError(f"{manifest} holds no pairs", field="data")
    kinds = {p.kind for p in pairs}
    if len(kinds) != 1:
        raise DataError(f"{manifest} mixes kinds {sorted(kinds)}; a set holds one kind", field="kind")
    ids = [p.id for p in pairs]
    if len(set(ids)) != len(ids):
        raise DataError(f"{manifest} repeats pair ids", field="id")
    return EvalSet(name=root.name, root=root, kind=kinds.pop(), pairs=tuple(pairs))


def find_sets(data: str | Path) -> list[EvalSet]:
    """``data`` is one set, or a folder of sets (every ``*/pairs.jsonl`` below it)."""
    root = Path(data)
    if not root.is_dir():
        raise DataError(f"--data {root}: no such folder", field="data")
    if (root / MANIFEST).is_file():
        return [load_set(root)]
    folders = sorted(p.parent for p in root.glob(f"*/{MANIFEST}"))
    if not folders:
        raise DataError(f"--data {root}: no {MANIFEST} in it or in its sub-folders", field="data")
    return [load_set(f) for f in folders]
