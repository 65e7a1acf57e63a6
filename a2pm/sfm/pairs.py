"""Step 1: which image pairs to match: exhaustive, or the union of a pairs file's,
sequential neighbours' and retrieval's (each image with its nearest by the maps'
retrieval descriptor).

Image names are paths relative to the images folder, with ``/`` separators, as
hloc and COLMAP write them.  A pairs file holds one pair per line, the two names
separated by a space (``#`` starts a comment line; blank lines are skipped).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from ..errors import InputError
from ..text_files import word_lines

__all__ = ["IMAGE_SUFFIXES", "list_images", "exhaustive_pairs", "sequential_pairs", "read_pairs",
           "retrieval_pairs", "union", "check_count", "select", "main"]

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
    check_count(overlap, "sequential")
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
    unknown: dict[str, int] = {}  # name -> first line: every one is listed, not the first only
    for number, line, parts in word_lines(text):
        where = f"{path} line {number}"
        if len(parts) != 2:
            raise InputError(f"{where}: expected two image names separated by a space, got "
                             f"{line[:120]!r}", field="pairs")
        a, b = parts
        missing = [n for n in (a, b) if n not in known]
        for name in missing:
            unknown.setdefault(name, number)
        if missing:
            continue
        if a == b:
            raise InputError(f"{where}: an image paired with itself ({a!r})", field="pairs")
        key = (a, b) if a < b else (b, a)
        if key not in seen:
            seen.add(key)
            pairs.append((a, b))
    if unknown:
        listed = ", ".join(f"{n!r} (line {line})" for n, line in list(unknown.items())[:10])
        more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
        raise InputError(f"{path}: {len(unknown)} image name(s) not in the images folder: "
                         f"{listed}{more}", field="pairs")
    if not pairs:
        raise InputError(f"{path}: no pairs in the file", field="pairs")
    return pairs


def retrieval_pairs(descriptors: Mapping[str, np.ndarray], n: int, feature_conf: Mapping,
                    retrieval_conf: Mapping | None = None) -> list[tuple[str, str]]:
    """Each image with its ``n`` nearest images by the retrieval descriptor that maps use
    (:class:`a2pm.localize.retrieval.RetrievalIndex`: VLAD over the images' own local
    ``descriptors``, name -> ``M x D``), each pair once, in name order.  Deterministic: the
    codebook's k-means is seeded."""
    check_count(n, "retrieval")
    from ..localize.retrieval import RetrievalIndex
    index = RetrievalIndex.fit(descriptors, dict(feature_conf), retrieval_conf)
    chosen = set()
    for i, name in enumerate(index.names):
        for other, _ in index.search(index.descriptors[i], n, exclude=[name]):
            chosen.add((name, other) if name < other else (other, name))
    return sorted(chosen)


def check_count(n, flag: str) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise InputError(f"--{flag} must be a positive whole number, got {n!r}", field=flag)
    return n


def union(*lists: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs of every list, each pair once (either order; the first orientation seen
    kept), in the order first seen."""
    out, seen = [], set()
    for pairs in lists:
        for a, b in pairs:
            key = (a, b) if a < b else (b, a)
            if key not in seen:
                seen.add(key)
                out.append((a, b))
    return out


def select(names: Sequence[str], pairs_file=None, exhaustive: bool = False,
           sequential: int | None = None, retrieval: int | None = None
           ) -> list[tuple[str, str]]:
    """The flags checked, and the pairs that need no features: every pair (``exhaustive``,
    or no flag at all), else the union of a ``pairs_file``'s and every image with its next
    ``sequential`` (video).  ``retrieval``'s pairs come later, from the per-image features
    (:func:`retrieval_pairs`), and join this list with :func:`union`."""
    if exhaustive and any(x is not None for x in (pairs_file, sequential, retrieval)):
        raise InputError("--exhaustive takes every pair; it does not combine with --pairs, "
                         "--sequential or --retrieval", field="pairs")
    if pairs_file is None and len(names) < 2:
        raise InputError(f"--images: one image only ({names[0]}); matching needs two",
                         field="images")
    if retrieval is not None:
        check_count(retrieval, "retrieval")
    if pairs_file is None and sequential is None and retrieval is None:
        return exhaustive_pairs(names)
    listed = read_pairs(pairs_file, names) if pairs_file is not None else []
    return union(listed, sequential_pairs(names, sequential) if sequential is not None else [])


def main(images_dir, pairs_file=None, exhaustive: bool = False, sequential: int | None = None,
         retrieval: int | None = None,
         descriptors: Callable[[list[str]], Mapping[str, np.ndarray]] | None = None,
         feature_conf: Mapping | None = None, retrieval_conf: Mapping | None = None
         ) -> tuple[list[str], list[tuple[str, str]]]:
    """The images of ``images_dir`` and the pairs to match (:func:`select`, then with
    ``retrieval`` each image with its nearest, from ``descriptors(names)``: the images'
    local descriptors by name, made with ``feature_conf``)."""
    names = list_images(images_dir)
    chosen = select(names, pairs_file, exhaustive, sequential, retrieval)
    if retrieval is not None:
        if descriptors is None:
            raise InputError("--retrieval needs the images' features: no engine given",
                             field="retrieval")
        chosen = union(chosen, retrieval_pairs(descriptors(names), retrieval,
                                               feature_conf or {}, retrieval_conf))
    return names, chosen
