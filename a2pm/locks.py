"""Writer locks: one holder at a time of a file, a folder or a map, across processes.

``flock`` on a lock file: the kernel frees it when its holder dies, however it dies, so a
killed run never leaves a lock behind.  The holder writes its pid into the file, so the one
refused can say who holds it.  Used by the SfM folder (``OUT_DIR/.lock``), ``a2pm map
extend`` (beside the map) and the service's map extensions (``.store/ID.extend.lock``).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path
from typing import Iterator

__all__ = ["Busy", "exclusive"]


class Busy(Exception):
    """The lock is held: ``holder`` is what its file says (a pid), or None."""

    def __init__(self, path: Path, holder: str | None):
        super().__init__(f"{path} is held by {holder or 'another process'}")
        self.path, self.holder = path, holder


@contextlib.contextmanager
def exclusive(path: str | os.PathLike) -> Iterator[None]:
    """Hold the lock file ``path`` for the block, or raise :class:`Busy` at once."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise Busy(path, f.read().strip() or None) from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
