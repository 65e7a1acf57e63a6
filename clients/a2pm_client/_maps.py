"""Map archives on the client side: :func:`pack_map` writes what ``a2pm map pack`` writes
(without importing a2pm: the standard library's tarfile and gzip).

The archive is a gzip'd tar of one top-level folder (the map folder's name) holding
``map.json`` and the files its manifest lists, the folders first, everything in sorted
order with owners, times and modes cleared (0644 files, 0755 folders), PAX format, so the
same map packs to the same tar bytes as :func:`a2pm.localize.pack`.  The map is checked
against its manifest first (every file there with its size and sha256, no file it does not
list), so a damaged map fails here, before it is uploaded.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import tarfile
import tempfile
from pathlib import Path, PurePosixPath

from ._errors import A2PMClientError

__all__ = ["pack_map", "check_map_folder", "InvalidMap", "MANIFEST"]

MANIFEST = "map.json"


class InvalidMap(A2PMClientError, ValueError):
    """A map folder that does not match its manifest (or is no map folder)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_map_folder(map_dir: str | os.PathLike) -> dict:
    """The manifest of the map folder ``map_dir`` after checking every file against it."""
    root = Path(map_dir)
    try:
        manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InvalidMap(f"{root} is not a map folder: cannot read its {MANIFEST} ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "a2pm-map" or \
            not isinstance(manifest.get("files"), dict):
        raise InvalidMap(f"{root}/{MANIFEST} is not an a2pm-map manifest")
    for rel, entry in manifest["files"].items():
        p = root / rel
        if PurePosixPath(rel).is_absolute() or ".." in rel.split("/"):
            raise InvalidMap(f"{root}: the manifest names an unsafe path {rel!r}")
        if not p.is_file() or p.is_symlink():
            raise InvalidMap(f"{root}: {rel} is missing")
        if p.stat().st_size != entry.get("bytes") or _sha256(p) != entry.get("sha256"):
            raise InvalidMap(f"{root}: {rel} does not match the manifest (size or sha256)")
    listed = set(manifest["files"]) | {MANIFEST}
    for p in root.rglob("*"):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink() or (not p.is_dir() and rel not in listed):
            raise InvalidMap(f"{root}: {rel} is not in the manifest")
    return manifest


def _normalise(info: tarfile.TarInfo) -> tarfile.TarInfo:
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.mtime = 0
    info.mode = 0o755 if info.isdir() else 0o644
    return info


def pack_map(map_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Check the map folder and write it as a tar.gz at ``out`` (default: a temporary
    file, which the caller removes).  Returns the archive's path."""
    map_dir = Path(map_dir)
    manifest = check_map_folder(map_dir)
    top = map_dir.resolve().name
    files = sorted([MANIFEST, *manifest["files"]])
    dirs = {str(p) for f in files for p in PurePosixPath(f).parents} - {"."}
    if out is None:
        fd, name = tempfile.mkstemp(prefix=f"{top}.", suffix=".tar.gz")
        os.close(fd)
        out = Path(name)
    out = Path(out)
    with open(out, "wb") as raw, \
            gzip.GzipFile(filename="", fileobj=raw, mode="wb", mtime=0) as gz, \
            tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
        tar.add(map_dir, arcname=top, recursive=False, filter=_normalise)
        for d in sorted(dirs):
            tar.add(map_dir / d, arcname=f"{top}/{d}", recursive=False, filter=_normalise)
        for f in files:
            tar.add(map_dir / f, arcname=f"{top}/{f}", recursive=False, filter=_normalise)
    return out
