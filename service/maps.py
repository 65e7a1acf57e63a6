"""The localization maps of a service: a folder of map folders (``A2PM_MAPS_DIR``).

The maps dir is the one source of truth, read (never cached beyond a manifest per
immutable version) by every process that needs it: the HTTP process (or each Ray ingress
replica) to list and resolve maps, each worker (or Ray matcher replica) to load the map
a job names.  On several machines it must be shared storage (docs/deploy.md).

Layout::

    MAPS_DIR/ID                 a map folder put there by hand (a2pm map unpack), or
    MAPS_DIR/ID -> .store/ID.V  a symbolic link to an uploaded version (POST /v1/maps)
    MAPS_DIR/.store/ID.V/       an uploaded map, never changed once in place
    MAPS_DIR/.tmp-*             uploads being unpacked and checked (removed at start once
                                an hour old)

An upload is unpacked into a temporary folder beside the maps dir's entries and checked
there (every member's path, every file's sha256 against ``map.json``:
:func:`a2pm.localize.unpack`); only then is the link ``ID`` replaced, atomically
(``os.replace`` of a new link).  A refused archive leaves nothing behind and the map
that had its id before stays.  A dropped version's folder (past the versions kept, rolled back, or deleted with its map) is
removed after ``deadline_s`` (a request that resolved it before still finishes) and at the
next start.

Versions (:mod:`service.map_versions`): an upload that replaces a map keeps the version
it replaces, up to ``keep_versions`` of them (``MAPS_DIR/.store/ID.history.json`` lists
them); ``rollback`` points the link back at the version before, atomically as an upload
does.  Changes of one map hold its lock, so two at once never lose one.

A map's ``checksum`` is the sha256 of its ``map.json``, which holds every other file's
sha256: the workers key their loaded :class:`a2pm.localize.Localizer` by id and checksum,
so a replaced map is loaded afresh and the old one dropped (:mod:`service.localizers`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import tarfile
import threading
import time
from pathlib import Path

from .errors import Conflict, InvalidOption, NotFound
from .map_versions import History, map_lock

__all__ = ["MapRegistry", "MAP_ID", "check_map_id"]

log = logging.getLogger(__name__)

#: a map id: a file name of letters, digits, ``.``, ``_``, ``-``, not starting with ``.``
MAP_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
MANIFEST = "map.json"
STORE = ".store"
TMP = ".tmp-"


def check_map_id(value: str, field: str = "id") -> str:
    if not isinstance(value, str) or not MAP_ID.match(value):
        raise InvalidOption(f"{field}: a map id is 1 to 128 letters, digits, '.', '_' or '-', "
                            f"not starting with '.' (got {value!r})", field=field)
    return value


class MapRegistry:
    """The maps of one maps dir: list, resolve, add (from an uploaded archive), delete."""

    def __init__(self, root: Path, max_map_bytes: int, grace_s: float = 120.0,
                 keep_versions: int = 3, max_ratio: float = 20.0,
                 min_free_bytes: int = 512 * 2 ** 20):
        self.root = Path(root)
        self.max_map_bytes = max_map_bytes
        self.max_ratio, self.min_free_bytes = max_ratio, min_free_bytes
        self.grace_s = grace_s
        self.keep_versions = keep_versions
        self._lock = threading.Lock()
        self._manifests: dict[tuple, dict] = {}  # (path, mtime_ns, size) -> summary

    # ------------------------------------------------------------------ reading
    def start(self) -> list[dict]:
        """Create the maps dir, remove what an interrupted upload or an old version left,
        and read every map (a broken one is logged and left out).  Returns the list."""
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / STORE).mkdir(exist_ok=True)
        # only what is old: another process sharing the maps dir may be uploading now
        old = time.time() - max(3600.0, 2 * self.grace_s)

        def stale(p: Path) -> bool:
            try:
                return p.lstat().st_mtime < old
            except OSError:
                return False
        for p in self.root.iterdir():
            if p.name.startswith(TMP) and stale(p):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        live = {os.path.realpath(p) for p in self.root.iterdir() if p.is_symlink()}
        for h in (self.root / STORE).glob("*.history.json"):  # the versions kept
            history = History.load(self.root / STORE, h.name[:-len(".history.json")])
            live |= {os.path.realpath(self.root / STORE / v["dir"]) for v in history.versions}
        for p in (self.root / STORE).iterdir():
            if p.is_dir() and os.path.realpath(p) not in live and stale(p):
                shutil.rmtree(p, ignore_errors=True)
        maps = self.list()
        log.info("a2pm: %d map(s) in %s", len(maps), self.root)
        return maps

    def _summary(self, map_id: str, path: Path) -> dict | None:
        """The listing of one map folder (None when it is not a readable map)."""
        manifest_path = path / MANIFEST
        try:
            st = manifest_path.stat()
        except OSError:
            return None
        key = (str(path), st.st_mtime_ns, st.st_size)
        if key in self._manifests:
            return {**self._manifests[key], "id": map_id}
        try:
            raw = manifest_path.read_bytes()
            m = json.loads(raw)
            if not isinstance(m, dict) or m.get("format") != "a2pm-map":
                raise ValueError("not an a2pm-map manifest")
            s = m.get("settings") or {}
            files = m.get("files") or {}
            out = {"id": map_id, "checksum": hashlib.sha256(raw).hexdigest(),
                   "path": str(path), "images": len(m.get("images") or []),
                   "reconstructions": [{k: r.get(k) for k in
                                        ("id", "n_images", "n_points3d",
                                         "mean_reprojection_error_px")}
                                       for r in m.get("models") or []],
                   "matcher": s.get("matcher"), "size": s.get("size"),
                   "settings": s, "created": m.get("created"),
                   "bytes": int(sum(int(f.get("bytes", 0)) for f in files.values()))}
        except (OSError, ValueError, TypeError, AttributeError) as exc:
            log.warning("map %s at %s is unreadable: %s", map_id, path, exc)
            return None
        if len(self._manifests) > 1024:
            self._manifests.clear()
        self._manifests[key] = out
        return dict(out)

    def list(self) -> list[dict]:
        """Every readable map, by id."""
        out = []
        try:
            entries = sorted(self.root.iterdir())
        except OSError:
            return out
        for p in entries:
            if MAP_ID.match(p.name) and p.is_dir():
                s = self._summary(p.name, Path(os.path.realpath(p)))
                if s is not None:
                    out.append(s)
        return out

    def get(self, map_id: str, field: str = "map", history: bool = False) -> dict:
        """The map ``map_id`` (its summary, ``path`` the folder of this version, ``version``
        and with ``history`` the versions kept), or 404."""
        if isinstance(map_id, str) and MAP_ID.match(map_id):
            p = self.root / map_id
            if p.is_dir():
                folder = Path(os.path.realpath(p))
                s = self._summary(map_id, folder)
                if s is not None:
                    # the version by its folder (not "the last one": a change landing between
                    # reading the link and the history must not relabel this version)
                    h = History.load(self.root / STORE, map_id)
                    entry = next((v for v in reversed(h.versions) if v["dir"] == folder.name
                                  and v["checksum"] == s["checksum"]), None)
                    s["version"] = entry["version"] if entry else 1
                    if history:
                        s["history"] = h.public() if entry else []
                    return s
        raise NotFound(f"{field}: no map has the id {map_id!r} (GET /v1/maps lists them; "
                       "upload one with POST /v1/maps)", field=field)

    def live(self) -> dict[str, str]:
        """``{id: checksum}`` of every map now (the workers drop the others)."""
        return {m["id"]: m["checksum"] for m in self.list()}

    # ------------------------------------------------------------------ writing
    @staticmethod
    def archive_top(archive: Path) -> str | None:
        """The name of the archive's top-level folder (its first member), or None."""
        try:
            with tarfile.open(archive, mode="r:gz") as tar:
                first = tar.next()
        except Exception:  # noqa: BLE001 - a bad archive: unpack says why
            return None
        if first is None:
            return None
        parts = [p for p in first.name.split("/") if p not in ("", ".")]
        return parts[0] if parts else None

    def unpack_limits(self) -> dict:
        """What an upload may unpack to (a2pm.localize.archive's limits; GET /v1/info)."""
        from a2pm.localize.archive import DEFAULT_LIMITS
        return {"max_archive_bytes": self.max_map_bytes,
                "max_bytes": min(DEFAULT_LIMITS["max_bytes"], 4 * self.max_map_bytes),
                "max_ratio": self.max_ratio, "min_free_bytes": self.min_free_bytes}

    def tmp_path(self, what: str) -> Path:
        """A fresh name beside the maps (removed at start if left behind)."""
        self.root.mkdir(parents=True, exist_ok=True)
        return self.root / f"{TMP}{what}.{secrets.token_hex(6)}"

    def add(self, archive: Path, map_id: str | None = None,
            replace: bool = True) -> tuple[dict, bool]:
        """Unpack and check ``archive``, then make it map ``map_id`` (default: the archive's
        folder name).  Returns (its summary, whether it replaced a map).  Raises
        :class:`a2pm.errors.ArchiveError` (nothing changed; 409 when the id is taken and
        ``replace`` is false) or 422 for an invalid id."""
        from a2pm.errors import ArchiveError
        from a2pm.localize.archive import unpack
        limits = self.unpack_limits()
        if map_id is None:
            map_id = self.archive_top(archive)
            if map_id is None:  # not a readable tar.gz: unpack says why
                probe = self.tmp_path("probe")
                try:
                    unpack(archive, probe / "map", limits=limits)
                finally:
                    shutil.rmtree(probe, ignore_errors=True)
                raise ArchiveError("the archive holds no map folder", reason="not_a_map")
            if not MAP_ID.match(map_id):
                raise InvalidOption(f"the archive's folder {map_id!r} is not a valid map id: "
                                    "send one in the id field (letters, digits, '.', '_', '-')",
                                    field="id")
        check_map_id(map_id)
        link = self.root / map_id
        if not replace and (link.exists() or link.is_symlink()):
            raise ArchiveError(f"a map with the id {map_id!r} exists; send replace=true to "
                               "replace it", reason="exists", field="id")
        staging = self.tmp_path(f"unpack-{map_id}")
        staging.mkdir()
        try:
            unpacked = unpack(archive, staging / "map", limits=limits)
            checksum = hashlib.sha256((unpacked / MANIFEST).read_bytes()).hexdigest()
            version = self.root / STORE / f"{map_id}.{checksum[:16]}.{secrets.token_hex(3)}"
            version.parent.mkdir(exist_ok=True)
            os.replace(unpacked, version)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        store = self.root / STORE
        with self._lock, map_lock(store, map_id):
            replaced = link.exists() or link.is_symlink()
            if not replace and replaced:
                shutil.rmtree(version, ignore_errors=True)
                raise ArchiveError(f"a map with the id {map_id!r} exists", reason="exists",
                                   field="id")
            history = History.load(store, map_id)
            self._adopt(link, history)
            self._point(link, version)
            entry, dropped = history.add(version.name, checksum, _image_names(version), "upload",
                                     self.keep_versions)
            history.save()
        for folder in dropped:
            self._remove_later(store / folder)
        # this upload's version, even when another change of the id landed right after it
        return {**self._summary(map_id, version), "version": entry["version"]}, replaced

    def _point(self, link: Path, folder: Path) -> None:
        """Make the entry ``link`` point at ``folder``, atomically: a reader sees the old
        version or the new one."""
        tmp_link = self.tmp_path(f"link-{link.name}")
        os.symlink(os.path.relpath(folder, self.root), tmp_link)
        os.replace(tmp_link, link)

    def _adopt(self, link: Path, history: History) -> None:
        """The version ``link`` shows now, put in ``history`` when it is not its current one
        (a map uploaded before versions were kept, or a folder put there by hand, which is
        moved into the store: its entry becomes a link like an upload's)."""
        if not (link.exists() or link.is_symlink()):
            return
        target = Path(os.path.realpath(link))
        if history.current and os.path.realpath(self.root / STORE / history.current["dir"]) \
                == str(target):
            return
        if not link.is_symlink():
            moved = self.root / STORE / f"{link.name}.folder.{secrets.token_hex(3)}"
            os.replace(link, moved)
            self._point(link, moved)
            target, source = moved, "folder"
        else:
            source = "upload"
        try:
            checksum = hashlib.sha256((target / MANIFEST).read_bytes()).hexdigest()
        except OSError:
            return  # not a readable map: nothing to roll back to
        history.add(target.name, checksum, _image_names(target), source, self.keep_versions)

    def rollback(self, map_id: str) -> dict:
        """Point map ``map_id`` back at its version before the current one (404 unknown
        map, 409 no earlier version kept); the current version is dropped."""
        self.get(map_id)
        link, store = self.root / map_id, self.root / STORE
        with self._lock, map_lock(store, map_id):
            history = History.load(store, map_id)
            self._adopt(link, history)
            try:
                previous, dropped = history.rollback()
            except LookupError:
                raise Conflict(f"map {map_id!r} has no earlier version to go back to (it keeps "
                               f"{self.keep_versions}; GET /v1/maps/{map_id} lists them)",
                               field="map") from None
            self._point(link, store / previous["dir"])
            history.save()
        self._remove_later(store / dropped)
        return self.get(map_id, history=True)

    # ------------------------------------------------------------------ extensions
    def extending(self, map_id: str):
        """The map's extension slot, held for a whole extension (``.store/ID.extend.lock``:
        across the processes sharing the maps dir, freed by the kernel when its holder
        dies); a second extension of the same map at once gets 409 (reason ``extending``)."""
        import contextlib

        from a2pm.locks import Busy, exclusive

        @contextlib.contextmanager
        def slot():
            try:
                with exclusive(self.root / STORE / f"{map_id}.extend.lock"):
                    yield
            except Busy:
                raise Conflict(f"map {map_id!r} is being extended by another request; send "
                               "these images when it is done (GET /v1/maps/{id} shows the new "
                               "version)", field="map", reason="extending") from None
        return slot()

    def check_space(self, need: int, field: str = "images") -> None:
        """507 (reason no_space) when writing ``need`` bytes would leave the maps dir's disk
        with less than ``min_free_bytes``."""
        from a2pm.errors import ArchiveError
        free = shutil.disk_usage(self.root).free
        if free - need < self.min_free_bytes:
            raise ArchiveError(f"the maps dir's disk is too full: {free} bytes free, this "
                               f"needs up to {need} and {self.min_free_bytes} must stay free "
                               "(map_min_free_bytes)", reason="no_space", field=field)

    def commit(self, map_id: str, base_checksum: str, folder: Path, source: str) -> dict:
        """Make ``folder`` (a grown copy of the version ``base_checksum``) the map's new
        version, atomically, unless the map changed meanwhile (409: nothing is lost, the
        folder is removed) or was deleted (404)."""
        link, store = self.root / map_id, self.root / STORE
        version = None
        try:
            with self._lock, map_lock(store, map_id):
                current = self._summary(map_id, Path(os.path.realpath(link))) \
                    if link.is_dir() else None
                if current is None:
                    raise NotFound(f"map {map_id!r} was deleted while it was extended",
                                   field="map")
                if current["checksum"] != base_checksum:
                    raise Conflict(f"map {map_id!r} changed while it was extended (an upload "
                                   "or a rollback); nothing was added: send the images again",
                                   field="map", reason="changed")
                checksum = hashlib.sha256((folder / MANIFEST).read_bytes()).hexdigest()
                version = store / f"{map_id}.{checksum[:16]}.{secrets.token_hex(3)}"
                os.replace(folder, version)
                history = History.load(store, map_id)
                self._adopt(link, history)
                self._point(link, version)
                entry, dropped = history.add(version.name, checksum, _image_names(version),
                                             source, self.keep_versions)
                history.save()
                made = {**self._summary(map_id, version), "version": entry["version"],
                        "history": history.public()}
        finally:
            if folder.exists():
                shutil.rmtree(folder, ignore_errors=True)
        for old in dropped:
            self._remove_later(store / old)
        return made

    def _detach(self, link: Path) -> Path | None:
        """What the entry ``link`` points at now, so it can be removed once replaced; a
        plain folder (put there by hand) is first moved aside (the only non-atomic step)."""
        if link.is_symlink():
            return Path(os.path.realpath(link))
        if link.is_dir():
            aside = self.tmp_path(f"old-{link.name}")
            os.replace(link, aside)
            return aside
        return None

    def delete(self, map_id: str) -> dict:
        """Remove map ``map_id`` and every version it keeps (404 when unknown); returns
        what it was."""
        summary = self.get(map_id)
        link, store = self.root / map_id, self.root / STORE
        with self._lock, map_lock(store, map_id):
            history = History.load(store, map_id)
            if link.is_symlink():
                old = Path(os.path.realpath(link))
                link.unlink()
            else:
                old = self._detach(link)
            History.path_of(store, map_id).unlink(missing_ok=True)
        folders = {os.path.realpath(store / v["dir"]) for v in history.versions}
        folders |= {str(old)} if old is not None else set()
        for folder in folders:
            self._remove_later(Path(folder))
        return summary

    def remove_later(self, path: Path) -> None:
        """Remove ``path`` after the grace time (a job may still be writing it)."""
        self._remove_later(path)

    def _remove_later(self, path: Path) -> None:
        """Remove an old version once the requests that resolved it are done."""
        def remove():
            time.sleep(self.grace_s)
            shutil.rmtree(path, ignore_errors=True)
        threading.Thread(target=remove, name="a2pm-map-gc", daemon=True).start()


def _image_names(folder: Path) -> list[str]:
    """The database images a map folder's manifest lists."""
    try:
        return list(json.loads((folder / MANIFEST).read_text(encoding="utf-8")).get("images")
                    or [])
    except (OSError, ValueError, AttributeError):
        return []
