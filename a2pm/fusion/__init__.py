"""A2PM cropping and fusion (SPEC 6): crop E -> C, point matching in areas, GAM.

Every coordinate in and out is in pixels of the caller's original images (x right,
y down; boxes ``(x0, y0, x1, y1)`` with x1/y1 exclusive, points pixel-centre based).
"""

from __future__ import annotations

from ._conf import default_conf
from .boxes import clip_box, occupancy, parse_area_pairs, points_inside, union_area
from .crop import Crop, crop_area, crop_window, expand_box_to_aspect, pm_input_size
from .fuser import AreaFusion
from .gam import AreaRecord, FusionResult, dedupe_matches, geometric_area_matching
from .matching import AreaPairMatches, match_area_pairs, match_area_pairs_detailed, match_global

__all__ = [
    "default_conf", "AreaFusion", "FusionResult", "AreaRecord", "AreaPairMatches", "Crop",
    "crop_area", "crop_window", "expand_box_to_aspect", "pm_input_size",
    "match_area_pairs", "match_area_pairs_detailed", "match_global",
    "geometric_area_matching", "dedupe_matches",
    "parse_area_pairs", "clip_box", "points_inside", "union_area", "occupancy",
]
