"""A map as one file: ``pack`` writes a tar.gz of the map folder, ``unpack`` reads one back
safely (the function a service calls on an uploaded map).

The archive holds one top-level folder (the map's name) and, in it, ``map.json`` and the
files the manifest lists, regular files and folders only, in sorted order with their
owners and times cleared, so the same map packs to the same bytes.

:func:`unpack` refuses, with :class:`~a2pm.errors.ArchiveError` (its ``reason`` one of
:data:`REASONS`) and nothing left behind:

- ``corrupt``: not a gzip'd tar, or damaged; ``truncated``: it ends early;
- ``unsafe_path``: a member's name is absolute, holds ``..``, or lies outside the one
  top-level folder; ``link``: a symbolic or hard link, a device, a FIFO;
- ``oversize``: the archive, a member, the members' count or the bytes written past the
  limits (counted as the bytes are written, so a member that lies about its size in its
  header is still stopped), or the bytes written more than ``max_ratio`` times the
  compressed bytes read so far (a gzip bomb: stopped after ``ratio_free_bytes``);
- ``no_space``: writing would leave less than ``min_free_bytes`` free on the target's disk,
  or the disk is full (HTTP 507);
- ``not_a_map``: no ``map.json``, or one that is not an a2pm map's;
  ``checksum``: a file's size or sha256 is not the manifest's, a listed file missing or a
  file not listed;
- ``exists``: the target folder is already there (``overwrite`` replaces it).

The members are extracted into a temporary folder beside the target, checked there against
the manifest (every sha256), and only then renamed into place.
"""

from __future__ import annotations

import errno
import gzip
import io
import os
import shutil
import tarfile
import tempfile
import zlib
from pathlib import Path, PurePosixPath

from ..errors import ArchiveError, InputError
from .maps import MANIFEST, check_name, verify

__all__ = ["pack", "unpack", "REASONS", "DEFAULT_LIMITS"]

REASONS = ("corrupt", "truncated", "unsafe_path", "link", "oversize", "not_a_map", "checksum",
           "exists", "no_space")

DEFAULT_LIMITS = {
    # choice: a map of ~1000 images at 1536 x 1024 with their features is ~2.5 GB
    "max_archive_bytes": 4 * 2 ** 30,
    "max_bytes": 8 * 2 ** 30,     # everything extracted together
    "max_member_bytes": 2 * 2 ** 30,
    "max_members": 200_000,
    # choice: the bytes written may reach max_ratio x the compressed bytes read so far (past
    # the first ratio_free_bytes): a map is JPEGs, float features and COLMAP binaries, which
    # gzip hardly shrinks (a 4-image fountain-P11 map with ALIKED features: 1.09x), while a
    # gzip of zeros inflates ~1000x and is stopped after ratio_free_bytes (16 MiB) of
    # writing (measured: 5 members of 1.9 GB of zeros, 9.9 MB, refused after 17.8 MB
    # written, in 0.07 s)
    "max_ratio": 20.0,
    "ratio_free_bytes": 16 * 2 ** 20,
    # choice: room left on the disk of the target while writing (a full disk fails every
    # other write of the machine: refused before it is full, 507)
    "min_free_bytes": 512 * 2 ** 20,
}

_CHUNK = 1 << 20


def _normalise(info: tarfile.TarInfo) -> tarfile.TarInfo:
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.mtime = 0
    info.mode = 0o755 if info.isdir() else 0o644
    return info


def pack(map_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Check the map (every sha256, no file outside the manifest) and write it as a tar.gz
    (default ``MAP.tar.gz`` beside it), atomically.  Returns the archive's path."""
    from ..atomic import atomic_path
    map_dir = Path(map_dir)
    manifest = verify(map_dir, checksums=True, exact=True)
    out = Path(out) if out is not None else map_dir.with_name(map_dir.name + ".tar.gz")
    top = map_dir.resolve().name
    files = sorted([MANIFEST, *manifest["files"]])
    dirs = sorted({str(PurePosixPath(f).parent) for f in files} - {"."})
    dirs = sorted({str(p) for d in dirs for p in [PurePosixPath(d), *PurePosixPath(d).parents]}
                  - {"."})
    with atomic_path(out, suffix=".tar.gz") as tmp:
        with open(tmp, "wb") as raw, gzip.GzipFile(filename="", fileobj=raw, mode="wb", mtime=0) as gz, \
                tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
            tar.add(map_dir, arcname=top, recursive=False, filter=_normalise)
            for d in dirs:
                tar.add(map_dir / d, arcname=f"{top}/{d}", recursive=False, filter=_normalise)
            for f in files:
                tar.add(map_dir / f, arcname=f"{top}/{f}", recursive=False, filter=_normalise)
    return out


def _refuse(reason: str, message: str) -> ArchiveError:
    return ArchiveError(message, reason=reason)


def _member_path(name: str, top: str | None) -> tuple[str, str]:
    """(top-level folder, path inside it) of a member, or an unsafe_path refusal."""
    if name.startswith("/") or "\\" in name or "\0" in name:
        raise _refuse("unsafe_path", f"archive member {name!r} has an absolute or odd path")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if not parts or any(p == ".." for p in parts):
        raise _refuse("unsafe_path", f"archive member {name!r} escapes the archive")
    if top is not None and parts[0] != top:
        raise _refuse("unsafe_path", f"archive member {name!r} is outside its folder {top!r} "
                                     "(an archive holds one map folder)")
    rest = "/".join(parts[1:])
    if rest:
        try:
            check_name(rest, field="archive")
        except InputError:
            raise _refuse("unsafe_path", f"archive member {name!r} has an unsafe path") from None
    return parts[0], rest


def unpack(archive: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False,
           limits: dict | None = None) -> Path:
    """Extract the map archive ``archive`` into the folder ``out`` and verify it (see the
    module's docstring for what is refused).  Returns ``out``.  On any refusal nothing is
    left at ``out`` (an earlier map there stays as it was)."""
    limits = {**DEFAULT_LIMITS, **(limits or {})}
    unknown = set(limits) - set(DEFAULT_LIMITS)
    if unknown:
        raise InputError(f"unknown archive limit(s): {', '.join(sorted(unknown))}",
                         field="limits")
    archive, out = Path(archive), Path(out)
    if not archive.is_file():
        raise InputError(f"no such archive: {archive}", field="archive")
    size = archive.stat().st_size
    if size > limits["max_archive_bytes"]:
        raise _refuse("oversize", f"the archive is {size} bytes, over the limit of "
                                  f"{limits['max_archive_bytes']}")
    if out.exists() and not overwrite:
        raise _refuse("exists", f"{out} exists already; choose another folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}.unpack.", dir=out.parent))
    for key in DEFAULT_LIMITS:
        value = limits[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0 or \
                (key == "max_ratio" and value < 1):
            raise InputError(f"archive limit {key}: expected a number >= "
                             f"{1 if key == 'max_ratio' else 0}, got {value!r}", field="limits")
    try:
        _extract(archive, staging, limits)
        tops = [p for p in staging.iterdir()]
        if len(tops) != 1 or not tops[0].is_dir():
            raise _refuse("not_a_map", "the archive holds no map folder")
        root = tops[0]
        if not (root / MANIFEST).is_file():
            raise _refuse("not_a_map", f"the archive's folder {root.name!r} holds no {MANIFEST}")
        try:
            verify(root, checksums=True, exact=True)
        except InputError as exc:
            reason = getattr(exc, "reason", "checksum")
            raise _refuse(reason, exc.message.replace(str(root), "the archive's map")) from None
        if out.exists():
            shutil.rmtree(out) if out.is_dir() and not out.is_symlink() else out.unlink()
        os.replace(root, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out


def _check_written(written: int, raw, dest: Path, block: int, limits: dict) -> None:
    """The limits that hold while bytes are written: the ratio to the compressed bytes read
    so far (``raw``: the archive file under the gzip stream), the total, the free disk."""
    if written > limits["max_bytes"]:
        raise _refuse("oversize", f"the archive unpacks to more than {limits['max_bytes']} bytes")
    if written > limits["ratio_free_bytes"]:
        read = max(raw.tell(), 1)
        if written > limits["max_ratio"] * read:
            raise _refuse("oversize", f"the archive inflates more than {limits['max_ratio']:g} "
                                      f"times ({written} bytes from the first {read} "
                                      "compressed): a map does not compress so well")
    free = shutil.disk_usage(dest).free
    if free - block < limits["min_free_bytes"]:
        raise _refuse("no_space", f"the disk of the maps has {free} bytes free; unpacking on "
                                  f"would leave less than {limits['min_free_bytes']}")


def _extract(archive: Path, dest: Path, limits: dict) -> None:
    written = members = 0
    top = None
    try:
        with open(archive, "rb") as raw, gzip.GzipFile(fileobj=raw, mode="rb") as gz, \
                tarfile.open(fileobj=gz, mode="r:") as tar:
            for info in tar:  # streaming: a member at a time, nothing trusted from headers
                members += 1
                if members > limits["max_members"]:
                    raise _refuse("oversize", f"more than {limits['max_members']} members")
                if info.issym() or info.islnk():
                    raise _refuse("link", f"archive member {info.name!r} is a link; links "
                                          "are refused")
                if not (info.isfile() or info.isdir()):
                    raise _refuse("link", f"archive member {info.name!r} is not a regular file "
                                          "or folder (device, FIFO)")
                first, rest = _member_path(info.name, top)
                top = top or first
                target = dest / first / rest if rest else dest / first
                if info.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                if info.size > limits["max_member_bytes"]:
                    raise _refuse("oversize", f"archive member {info.name!r} is {info.size} "
                                              f"bytes, over the limit of "
                                              f"{limits['max_member_bytes']}")
                if target.exists():
                    raise _refuse("unsafe_path", f"archive member {info.name!r} appears twice")
                target.parent.mkdir(parents=True, exist_ok=True)
                src = tar.extractfile(info)
                n = 0
                with open(target, "xb") as f:
                    while True:
                        block = src.read(_CHUNK)
                        if not block:
                            break
                        n += len(block)
                        written += len(block)
                        if n > limits["max_member_bytes"]:
                            raise _refuse("oversize", f"archive member {info.name!r} unpacks "
                                                      f"to more than "
                                                      f"{limits['max_member_bytes']} bytes")
                        _check_written(written, raw, dest, len(block), limits)
                        f.write(block)
                if n != info.size:
                    raise _refuse("truncated", f"archive member {info.name!r} ends after {n} "
                                               f"of its {info.size} bytes")
            # tar stops at a block of zeros; the rest of the stream must be zeros too, and
            # reading it to its end checks gzip's CRC and length (damage after that point)
            while True:
                block = gz.read(_CHUNK)
                if not block:
                    break
                if block.strip(b"\0"):
                    raise _refuse("corrupt", "the archive holds data after its end-of-archive "
                                             "marker")
    except ArchiveError:
        raise
    except (EOFError, gzip.BadGzipFile) as exc:
        reason = "truncated" if isinstance(exc, EOFError) else "corrupt"
        raise _refuse(reason, f"the archive is {reason} ({exc})") from None
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise _refuse("no_space", f"the disk of the maps is full ({exc.strerror})") from None
        text = str(exc)
        reason = "truncated" if "unexpected end" in text or "end of" in text.lower() else "corrupt"
        raise _refuse(reason, f"the archive is {reason}: {text or type(exc).__name__}") from None
    except (tarfile.TarError, zlib.error, io.UnsupportedOperation) as exc:
        text = str(exc)
        reason = "truncated" if "unexpected end" in text or "end of" in text.lower() else "corrupt"
        raise _refuse(reason, f"the archive is {reason}: {text or type(exc).__name__}") from None
    if top is None:
        raise _refuse("not_a_map", "the archive is empty")
