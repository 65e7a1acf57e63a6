"""``area="none"``: no area matching; the pipeline matches the whole images only.

Returns no area pairs **(choice)**: with no areas, fusion falls back to the
whole-image point matches (SPEC 6, GAM step 5), which is exactly plain point
matching.  One whole-image pair instead would run the point matcher on the
same two images a second time (as an "area") for the same matches.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

from ..area_graph import AreaGraph
from .base import AreaMatch, AreaMatcher

__all__ = ["NoneAreaMatcher"]


class NoneAreaMatcher(AreaMatcher):
    """The trivial area matcher: always an empty list."""

    name = "none"
    default_conf = MappingProxyType({})
    needs_graphs = False

    def _match(self, image0: np.ndarray, image1: np.ndarray, graph0: AreaGraph | None,
               graph1: AreaGraph | None, timings: dict[str, float], counts: dict[str, int]
               ) -> list[AreaMatch]:
        return []
