"""Step 1: which image pairs to match.

Image names are paths relative to the images folder, with ``/`` separators, as
hloc and COLMAP write them.  A pairs file holds one pair per line, the two names
separated by a space (``#`` starts a comment line; blank lines are skipped).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

from ..errors import InputError

__all__ = ["IMAGE_SUFFIXES", "list_images", "exhaustive_pairs", "sequential_pairs", "read_pairs",
           "main"]

# what a2pm.image_io.decode_image reads (OpenCV's decoders)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff", ".bmp", ".pgm", ".ppm",
                  ".pnm", ".pbm")


def list_images(images_dir: str | os.PathLike) -> list[str]:
    """Every image below ``images_dir`` (recursively), as sorted relative names."""
    root = Path(images_dir)
    if not root.is_dir():
        raise InputError(f"--images: no such folder: {root}", field="images")
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise InputError(f"--images: no images in {root} (looked for "
                         f"{', '.join(IMAGE_SUFFIXES)})", field="images")
    return names


def exhaustive_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """All ``n (n - 1) / 2`` pairs, each once, in name order."""
    names = sorted(names)
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


def sequential_pairs(names: Sequence[str], overlap: int) -> list[tuple[str, str]]:
    """Each image (by sorted name) with the next ``overlap`` images."""
    if not isinstance(overlap, int) or isinstance(overlap, bool) or overlap < 1:
        raise InputError(f"--sequential must be a positive whole number, got {overlap!r}",
                         field="sequential")
    names = sorted(names)
    return [(a, names[j]) for i, a in enumerate(names)
            for j in range(i + 1, min(i + 1 + overlap, len(names)))]


def read_pairs(path: str | os.PathLike, names: Iterable[str]) -> list[tuple[str, str]]:
    """The pairs of a pairs file, checked against the images there are.

    A malformed line or a name that is not an image of the folder raises
    :class:`~a2pm.errors.InputError` naming the file and the line number.  A pair
    given twice (either order) is kept once.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--pairs: cannot read {path}: {exc}", field="pairs") from None
    known = set(names)
    pairs, seen = [], set()
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path} line {number}"
        if len(parts) != 2:
            raise InputError(f"{where}: expected two image names separated by a space, got "
                             f"{line[:120]!r}", field="pairs")
        a, b = parts
        for name in (a, b):
            if name not in known:
                raise InputError(f"{where}: no image {name!r} in the images folder", field="pairs")
        if a == b:
            raise InputError(f"{where}: an image paired with itself ({a!r})", field="pairs")
        key = (a, b) if a < b else (b, a)
        if key not in seen:
            seen.add(key)
            pairs.append((a, b))
    if not pairs:
        raise InputError(f"{path}: no pairs in the file", field="pairs")
    return pairs


def main(images_dir, pairs_file=None, exhaustive: bool = False, sequential: int | None = None
         ) -> tuple[list[str], list[tuple[str, str]]]:
    """The images of ``images_dir`` and the pairs to match: from ``pairs_file``, every
    ``sequential`` neighbours, or all of them (``exhaustive``, the default)."""
    names = list_images(images_dir)
    if sum(x is not None and x is not False for x in (pairs_file, sequential, exhaustive or None)) > 1:
        raise InputError("give one of --pairs, --exhaustive and --sequential", field="pairs")
    if pairs_file is not None:
        return names, read_pairs(pairs_file, names)
    if len(names) < 2:
        raise InputError(f"--images: one image only ({names[0]}); matching needs two",
                         field="images")
    if sequential is not None:
        return names, sequential_pairs(names, sequential)
    return names, exhaustive_pairs(names)
