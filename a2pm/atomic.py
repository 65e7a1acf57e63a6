"""Atomic writes: the one way a2pm puts a file (or a folder) on disk.

Everything goes to a temporary name beside its target first (``.tmp-<name>.*``, so
a reader never takes it for the real thing), is flushed to the disk (``fsync``),
and is then renamed onto the target (``os.replace``: atomic on one file system),
after which the folder's entry is flushed too.  A process killed at any moment, or
a power cut, leaves either the old file or the new one, never a half-written one;
a failed write leaves the target as it was and removes its temporary.

Used by every writer of the project: the SfM folder (pair store, database, h5
files, summary), maps and their archives, the evaluation's and benchmarks' JSON,
``a2pm match``'s files.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

__all__ = ["TMP_PREFIX", "atomic_path", "write_bytes_atomic", "write_text_atomic",
           "write_json_atomic", "json_safe"]

#: the prefix of every temporary name (a resumed run or a map loader skips them)
TMP_PREFIX = ".tmp-"


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # a platform without directory handles: the rename itself is atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_tree(path: Path) -> None:
    if path.is_dir():
        for sub in sorted(path.rglob("*")):
            if sub.is_file() and not sub.is_symlink():
                _fsync_file(sub)
        for sub in sorted(p for p in path.rglob("*") if p.is_dir()):
            _fsync_dir(sub)
        _fsync_dir(path)
    elif path.is_file():
        _fsync_file(path)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``): a folder replaced
    by another is never missing.  False where the call does not exist or is refused (then
    the caller replaces in two steps)."""
    import ctypes
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, suffix: str = "", sync: bool = True) -> Iterator[Path]:
    """A temporary path beside ``target`` (not yet created: some writers refuse an existing
    file); when the block ends without error it is flushed and renamed onto ``target``
    (a folder written there replaces the old folder: swapped in one step where Linux allows,
    so the target is never missing), else removed.  ``sync=False``
    skips the flushes (for caches and scratch files whose loss costs only a recompute)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=TMP_PREFIX + target.name + ".", suffix=suffix,
                                dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    tmp.unlink()
    try:
        yield tmp
        if sync:
            _fsync_tree(tmp)
        if target.is_dir() and not target.is_symlink():
            if not _exchange(tmp, target):  # no atomic swap here: the old folder goes first
                shutil.rmtree(target)
                os.replace(tmp, target)
            # else the old folder is now at tmp, removed below
        else:
            os.replace(tmp, target)
        if sync:
            _fsync_dir(target.parent)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes, mode: int | None = None) -> Path:
    """``data`` into ``path``; ``mode``: its permissions (default: the umask's, as ``open``)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
        if mode is not None:
            os.chmod(tmp, mode)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def json_safe(value: Any) -> Any:
    """Non-finite floats replaced by None, recursively (strict JSON has no Infinity); numpy
    scalars as Python numbers."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    item = getattr(value, "item", None)
    if item is not None and getattr(value, "shape", None) == ():
        return json_safe(item())
    return value


def write_json_atomic(path: str | os.PathLike, document: Any, indent: int | None = 1,
                      sort_keys: bool = False) -> Path:
    """Strict JSON (no NaN / Infinity: those become null) and a final newline."""
    text = json.dumps(json_safe(document), indent=indent, allow_nan=False, sort_keys=sort_keys)
    return write_text_atomic(path, text + "\n")
