"""The C allocator's settings for torch's large, short-lived CPU tensors (glibc only).

glibc's ``malloc`` gives an allocation above its mmap threshold pages of its own and
hands them back to the kernel on ``free``; below it, it returns the heap's free top to
the kernel once that passes the trim threshold.  The threshold starts at 128 KiB and
only grows as such blocks are freed, so a model run that makes and drops tens of MB
tensors (the mask decoder's ``(16, 1200, 256)`` image tokens, 20 MB each; DMESA's
similarity blocks; LighterGlue's attention) takes a fresh page fault on every 4 KiB
of every tensor.  Measured on 2 vCPUs: the mask decoder's 256 prompts of one image
took 300 k minor page faults and 2.59 s, with the settings below none and 1.42 s
(the same outputs); warm DMESA + XFeat+LighterGlue on rgbd 3.27 -> 2.72 s a pair
(issue 13's note has the runs).

:func:`tune` raises the mmap threshold to glibc's maximum (32 MiB) and keeps up to
``trim_threshold`` bytes of freed heap for reuse (default 512 MiB: a process holds
at most that much more than its live data).  ``A2PM_MALLOC_TUNING=0`` leaves the
allocator alone.  Entry points and :class:`a2pm.pipeline.Pipeline` call it; calling
it again does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

__all__ = ["tune", "MMAP_THRESHOLD", "TRIM_THRESHOLD"]

logger = logging.getLogger(__name__)

# mallopt(3) parameters
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 << 20   # glibc's upper limit on 64-bit (4 * 1024 * 1024 * sizeof(long))
TRIM_THRESHOLD = 512 << 20  # choice: freed heap kept for reuse; bounds the extra resident memory

_done: bool | None = None


def tune(trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Set glibc's mmap and trim thresholds once a process; True when they are set.

    False where the C library has no ``mallopt`` (macOS, musl) or ``A2PM_MALLOC_TUNING``
    is ``0``: the allocator then keeps its own settings, which only costs time."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("A2PM_MALLOC_TUNING", "1").strip() == "0":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    if not ok:
        logger.warning("mallopt refused the mmap / trim thresholds; large tensors page-fault")
    _done = ok
    return ok
