"""Steps 3-4 together: the stored pair matches -> merged keypoints -> the COLMAP
database and hloc's h5 files (each written to a temporary file, then renamed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

from . import merge as merge_step
from ._io import OUTPUTS, Camera, PairStore, write_pairs_file
from .colmap import write_database
from .h5 import write_features, write_matches

__all__ = ["OUTPUTS", "main"]  # OUTPUTS: defined in ._io (check_settings clears them)


def main(conf: Mapping | None, out_dir: str | os.PathLike, pairs: Sequence[tuple[str, str]],
         sizes: Mapping[str, tuple[int, int]], scales: Mapping[str, float],
         cameras: Mapping[str, Camera] | None = None) -> dict:
    """Read every pair of ``pairs`` from ``OUT_DIR/pairs/``, merge, write the exports.
    Returns the database counts (see :func:`a2pm.sfm.colmap.write_database`)."""
    out_dir = Path(out_dir)
    store = PairStore(out_dir)
    records = [store.read(a, b) for a, b in pairs]
    names = sorted({n for pair in pairs for n in pair})
    merged = merge_step.main(conf, records, scales)
    counts = write_database(out_dir / "database.db", names, sizes, merged, records, cameras)
    write_features(out_dir / "features.h5", names, sizes, merged)
    write_matches(out_dir / "matches.h5", merged)
    write_pairs_file(out_dir / "pairs.txt", pairs)
    return counts
