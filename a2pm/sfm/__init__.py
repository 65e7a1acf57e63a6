"""Structure from motion on area-to-point matches, in hloc's steps.

pairs (:mod:`.pairs`) -> pair matches, stored as they finish (:mod:`.match`) ->
one keypoint set per image (:mod:`.merge`) -> a COLMAP database (:mod:`.colmap`,
pycolmap) and hloc's h5 files (:mod:`.h5`, h5py) -> pycolmap's incremental mapping
and ``summary.json`` (:mod:`.reconstruction`).  :func:`match_pairs` and
:func:`sfm` run them in order (``a2pm match-pairs``, ``a2pm sfm``).
"""

from .run import default_conf, match_pairs, presets, resolve_conf, sfm

__all__ = ["default_conf", "presets", "resolve_conf", "match_pairs", "sfm"]
