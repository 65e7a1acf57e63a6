"""A map's versions: which uploaded (or extended) folders it has had, which one it is now.

``MAPS_DIR/.store/ID.history.json`` (written atomically) lists the versions kept, oldest
first, each ``{"version", "dir", "checksum", "created", "source", "images",
"images_added"}``; the link ``MAPS_DIR/ID`` points at the last one's folder.  Version
numbers only grow (``next``): a rolled-back version's number is never given again.  At
most ``keep`` versions are kept; the oldest beyond that is dropped (its folder removed once
the requests that resolved it are done).

Changes of one map (upload, rollback, delete; an extension later) hold its lock,
``MAPS_DIR/.store/ID.lock`` (``flock``: across the processes sharing the maps dir, freed by
the kernel when its holder dies); they wait for each other, so no change is lost.  A map
folder put in the maps dir by hand has no history file: it is version 1, with nothing to
roll back to.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
from pathlib import Path
from typing import Iterator

from a2pm.atomic import write_json_atomic

__all__ = ["History", "map_lock"]


@contextlib.contextmanager
def map_lock(store: Path, map_id: str) -> Iterator[None]:
    """The map's change lock (blocking: a second change waits for the first)."""
    store.mkdir(parents=True, exist_ok=True)
    with open(store / f"{map_id}.lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class History:
    """One map's version list (read with :meth:`load`, changed under :func:`map_lock`)."""

    def __init__(self, store: Path, map_id: str, versions: list[dict], next_version: int):
        self.store, self.map_id = store, map_id
        self.versions, self.next = versions, next_version

    @classmethod
    def path_of(cls, store: Path, map_id: str) -> Path:
        return store / f"{map_id}.history.json"

    @classmethod
    def load(cls, store: Path, map_id: str) -> "History":
        path = cls.path_of(store, map_id)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            return cls(store, map_id, list(doc["versions"]), int(doc["next"]))
        except FileNotFoundError:
            return cls(store, map_id, [], 1)
        except (OSError, ValueError, KeyError, TypeError):
            # an unreadable history: the current version stays served, its past is lost
            return cls(store, map_id, [], 1)

    def save(self) -> None:
        write_json_atomic(self.path_of(self.store, self.map_id),
                          {"map": self.map_id, "next": self.next, "versions": self.versions})

    @property
    def current(self) -> dict | None:
        return self.versions[-1] if self.versions else None

    def add(self, folder: str, checksum: str, images: list[str], source: str,
            keep: int) -> tuple[dict, list[str]]:
        """A new version (the folder's name under the store) made the current one.  Returns
        it and the folders of the versions dropped beyond ``keep``."""
        before = set(self.current["image_names"]) if self.current else set()
        entry = {"version": self.next, "dir": folder, "checksum": checksum,
                 "created": datetime.datetime.now(datetime.timezone.utc).isoformat(
                     timespec="seconds"),
                 "source": source, "images": len(images),
                 "images_added": sorted(set(images) - before) if before else [],
                 "image_names": sorted(images)}
        self.versions.append(entry)
        self.next += 1
        dropped = self.versions[:-keep] if len(self.versions) > keep else []
        self.versions = self.versions[len(dropped):]
        return entry, [v["dir"] for v in dropped]

    def rollback(self) -> tuple[dict, str]:
        """The current version dropped, the one before made current.  Returns the new
        current one and the dropped folder.  Raises LookupError when there is none before."""
        if len(self.versions) < 2:
            raise LookupError("no earlier version kept")
        dropped = self.versions.pop()
        return self.versions[-1], dropped["dir"]

    def public(self) -> list[dict]:
        """The history as the API gives it (no folder names, no image lists)."""
        return [{k: v[k] for k in ("version", "checksum", "created", "source", "images",
                                   "images_added")} for v in self.versions]
