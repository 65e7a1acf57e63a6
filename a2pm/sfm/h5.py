"""Step 4b: hloc's HDF5 files, written with h5py.

``features.h5``: a group per image name (nested at ``/``, as h5py does) with
``keypoints`` (K x 2 float32, pixels of the original image, the top-left pixel's
centre at (0, 0), hloc's convention), ``scores`` (K float32: how many pair
matches landed on the keypoint) and ``image_size`` ((width, height)).

``matches.h5``: a group per pair at ``names_to_pair(name0, name1)`` (hloc: the two
names with ``/`` replaced by ``-``, joined by ``/``) with ``matches0`` (K0 int32:
the index of the matched keypoint of image 1, -1 for none) and
``matching_scores0`` (K0 float16, 0 where unmatched), hloc's layout.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from ..atomic import atomic_path
from .merge import Merged

__all__ = ["names_to_pair", "write_features", "write_matches", "read_features", "read_matches"]


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_features(path: str | os.PathLike, names: Sequence[str],
                   sizes: Mapping[str, tuple[int, int]], merged: Merged) -> None:
    import h5py
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            for name in names:
                g = f.create_group(name)
                kps = merged.keypoints.get(name, np.zeros((0, 2)))
                g.create_dataset("keypoints", data=np.asarray(kps, dtype=np.float32))
                g.create_dataset("scores", data=np.asarray(
                    merged.observations.get(name, np.zeros(0)), dtype=np.float32))
                g.create_dataset("image_size", data=np.asarray(sizes[name], dtype=np.int64))


def write_matches(path: str | os.PathLike, merged: Merged) -> None:
    import h5py
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            for (n0, n1), pair in merged.pairs.items():
                k0 = len(merged.keypoints[n0])
                matches0 = np.full(k0, -1, dtype=np.int32)
                scores0 = np.zeros(k0, dtype=np.float16)
                matches0[pair.matches[:, 0]] = pair.matches[:, 1]
                scores0[pair.matches[:, 0]] = pair.scores
                g = f.require_group(names_to_pair(n0, n1))
                g.create_dataset("matches0", data=matches0)
                g.create_dataset("matching_scores0", data=scores0)


def read_features(path: str | os.PathLike, name: str) -> np.ndarray:
    """The keypoints of ``name`` (as hloc's ``get_keypoints`` reads them)."""
    import h5py
    with h5py.File(path, "r") as f:
        return np.asarray(f[name]["keypoints"])


def read_matches(path: str | os.PathLike, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """``(matches M x 2, scores M)`` of a pair (as hloc's ``get_matches`` reads them)."""
    import h5py
    with h5py.File(path, "r") as f:
        g = f[names_to_pair(name0, name1)]
        matches0 = np.asarray(g["matches0"])
        scores0 = np.asarray(g["matching_scores0"])
    idx = np.nonzero(matches0 >= 0)[0]
    return np.stack([idx, matches0[idx]], axis=1), scores0[idx]
