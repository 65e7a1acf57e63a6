"""Point matchers behind one interface; ``get_matcher(name)`` builds one by name."""

from __future__ import annotations

from typing import Any, Mapping

from ..errors import ConfigError
from .base import Matches, PointMatcher
from .lightglue import AlikedLightGlueMatcher, XFeatLighterGlueMatcher
from .sift import SIFTMatcher
from .xfeat import XFeatMatcher, XFeatStarMatcher

__all__ = ["Matches", "PointMatcher", "MATCHERS", "get_matcher", "available_matchers"]

MATCHERS: dict[str, type[PointMatcher]] = {
    cls.name: cls
    for cls in (SIFTMatcher, XFeatMatcher, XFeatStarMatcher, XFeatLighterGlueMatcher,
                AlikedLightGlueMatcher)
}


def available_matchers() -> list[str]:
    return list(MATCHERS)


def get_matcher(name: str, conf: Mapping[str, Any] | None = None, device="auto",
                cache=None) -> PointMatcher:
    """Build the matcher called ``name`` with ``conf`` overriding its defaults; with a
    ``cache`` (:class:`a2pm.cache.Cache`) a sparse matcher keeps per-image features in it."""
    try:
        cls = MATCHERS[name]
    except KeyError:
        raise ConfigError(f"unknown matcher '{name}'; allowed: {', '.join(MATCHERS)}",
                          field="matcher") from None
    return cls(conf, device=device, cache=cache)
