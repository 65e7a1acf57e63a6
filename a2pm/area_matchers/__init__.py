"""Area matchers behind one interface; ``get_area_matcher(name)`` builds one by name.

``mesa``: sparse area matching on the area graphs (SPEC 4); ``dmesa``: dense area
matching (SPEC 5); ``none``: no areas, whole-image matching only.
"""

from __future__ import annotations

from typing import Any, Mapping

from ..errors import ConfigError
from .base import DIRECTIONS, AreaMatch, AreaMatcher
from .dmesa import DMESA
from .mesa import MESA
from .none import NoneAreaMatcher

__all__ = ["AreaMatch", "AreaMatcher", "DIRECTIONS", "DMESA", "MESA", "NoneAreaMatcher",
           "AREA_MATCHERS", "available_area_matchers", "get_area_matcher"]

AREA_MATCHERS: dict[str, type[AreaMatcher]] = {cls.name: cls for cls in (DMESA, MESA, NoneAreaMatcher)}


def available_area_matchers() -> list[str]:
    return list(AREA_MATCHERS)


def get_area_matcher(name: str, conf: Mapping[str, Any] | None = None, device="auto",
                     cache=None) -> AreaMatcher:
    """Build the area matcher called ``name`` with ``conf`` overriding its defaults.

    ``cache``: an :class:`a2pm.cache.Cache` for per-image intermediate results
    (the dense descriptor maps of DMESA and MESA); None keeps nothing between calls.
    """
    try:
        cls = AREA_MATCHERS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown area matcher {name!r}; allowed: {', '.join(AREA_MATCHERS)}",
                          field="area") from None
    return cls(conf, device=device, cache=cache)
