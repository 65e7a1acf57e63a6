"""The ``localize`` job of a worker (or Ray matcher replica): its loaded maps.

Each worker keeps the maps it has used, loaded once (:meth:`a2pm.localize.Map.load`) and
shared by every request that names them, with one :class:`a2pm.localize.Localizer` per
set of localization settings on the worker's own pipeline (so the database images'
features are put into the worker's cache once per map and matcher, never per request).
They are keyed by map id and checksum (the sha256 of ``map.json``): a job naming another
checksum of the same id (the map was replaced) loads the new version and drops the old,
and every job carries the ids that exist now (``live``), so a deleted map is dropped at
the next job.  At most ``loaded_maps`` maps are kept, the least recently used dropped.
"""

from __future__ import annotations

import time
import weakref
from collections import OrderedDict

__all__ = ["run_localize", "run_extend", "localize_conf"]

#: per pipeline (one per process): map id -> _Loaded
_LOADED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


class _Loaded:
    def __init__(self, checksum: str, the_map):
        self.checksum, self.map = checksum, the_map
        self.localizers: OrderedDict[str, object] = OrderedDict()


#: the request options passed to the Localizer as they are, and echoed in the answer's settings
CONF_KEYS = ("k", "covisibility", "area", "matcher", "size", "max_matches", "min_inliers",
             "max_error_px", "rotations")


def localize_conf(options: dict, map_settings: dict) -> dict:
    """The :data:`a2pm.localize.default_conf` overrides of a request's options (None values
    left to the library: the map's matcher, size and matcher settings)."""
    conf = {k: options[k] for k in CONF_KEYS if options.get(k) is not None}
    if options.get("max_keypoints"):
        matcher = conf.get("matcher") or map_settings.get("matcher")
        base = dict(map_settings.get("matcher_conf") or {}) \
            if matcher == map_settings.get("matcher") else {}
        conf["matcher_conf"] = {**base, "max_keypoints": int(options["max_keypoints"])}
    return conf


def _loaded(pipeline, payload: dict, limit: int) -> tuple[_Loaded, float]:
    from a2pm.localize import Map
    maps = _LOADED.setdefault(pipeline, OrderedDict())
    live = payload.get("live") or {}
    for map_id in [m for m, entry in maps.items() if live.get(m) != entry.checksum]:
        del maps[map_id]  # deleted or replaced since
    map_id, checksum = payload["map"], payload["checksum"]
    entry = maps.get(map_id)
    t0 = time.perf_counter()
    if entry is None or entry.checksum != checksum:
        # the upload checked every sha256; here the sizes and the manifest's checksum
        the_map = Map.load(payload["path"], verify_checksums=False)
        import hashlib
        got = hashlib.sha256((the_map.path / "map.json").read_bytes()).hexdigest()
        if got != checksum:
            from a2pm.errors import InputError
            raise InputError(f"map {map_id!r} changed while it was being loaded; retry",
                             field="map")
        entry = maps[map_id] = _Loaded(checksum, the_map)
    maps.move_to_end(map_id)
    while len(maps) > limit:
        maps.popitem(last=False)
    return entry, time.perf_counter() - t0


def run_localize(pipeline, payload: dict, limit: int = 4) -> dict:
    """One query: ``payload`` has ``map``, ``checksum``, ``path``, ``live``, ``image``
    (uint8 array), ``K`` (or None), ``exif`` (the file's bytes, or None), ``options``."""
    import json

    from a2pm.localize import Localizer
    entry, load_s = _loaded(pipeline, payload, limit)
    conf = localize_conf(payload.get("options") or {}, entry.map.settings)
    key = json.dumps(conf, sort_keys=True)
    t0 = time.perf_counter()
    loc = entry.localizers.get(key)
    if loc is None:
        loc = entry.localizers[key] = Localizer(entry.map, conf, pipeline)
        while len(entry.localizers) > 8:  # choice: a few option sets per map
            entry.localizers.popitem(last=False)
    entry.localizers.move_to_end(key)
    warm = loc.warm()
    warm_s = time.perf_counter() - t0
    result = loc.localize(payload["image"], K=payload.get("K"), exif=payload.get("exif"))
    result["timings"] = {**result["timings"], "load": round(load_s + warm_s, 4)}
    result["warm"] = warm
    result["settings"] = {k: loc.conf[k] for k in CONF_KEYS}
    return result


def run_extend(pipeline, payload: dict) -> dict:
    """One map extension (``POST /v1/maps/{id}/images``): ``payload`` has ``path`` (the map's
    version to grow), ``out`` (where the grown copy goes, beside the maps), ``images``
    (``[name, encoded bytes, K or None]``) and ``options``.  A full disk answers 507 (the
    map stays as it was: the copy is written under a temporary name and removed)."""
    import errno

    from a2pm.errors import ArchiveError
    from a2pm.localize.extend import NewImage, extend
    images = [NewImage(name, data, K) for name, data, K in payload["images"]]
    conf = {"localize": localize_conf(payload.get("options") or {}, {})}
    try:
        out = extend(payload["path"], images, payload["out"], conf=conf, pipeline=pipeline)
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise ArchiveError("the maps dir's disk is full: the extended map could not be "
                               "written (the map stays as it was)", reason="no_space",
                               field="images") from None
        raise
    return out
