"""Two independent jobs at once in one process, each on its share of torch's threads.

The two images of a never-seen pair need the same per-image work (segmentation, DMESA's
descriptor maps; a point matcher's features of the two images or of their area crops,
:meth:`a2pm.point_matchers.base.PointMatcher._match_per_image`), and each image's work
is many small tensor ops (the SAM decoder runs hundreds of ops a prompt batch). torch's
intra-op threads split each op and meet at a barrier after it; on the reference machine
(2 vCPUs of a VM) 2 torch threads were no faster than 1 on the SAM decoder and XFeat*
(issue 13's note), while one image per thread with 1 torch thread each kept both cores
busy: two segmentations took 7.7-8.7 s at once against 9.4-14.0 s one after the other.

:func:`both` runs two callables at once, each with ``torch.get_num_threads() // 2``
threads (at least 1), and returns their results in order; with one torch thread, or
``A2PM_PARALLEL_IMAGES=0``, it runs them one after the other. An exception of either
propagates after both have ended. torch's thread count is per OS thread (an OpenMP
setting), so the caller's own count is restored afterwards.

Its users: a pair's per-image products (:meth:`a2pm.pipeline.Pipeline._prepare_pair`), a
matcher's two sides (``PointMatcher._match_per_image``), and DMESA's area pairs beside the
whole-image match that screens them (``Pipeline._match_by_areas``).  The service's
workers have one thread each; the area match of a request alone in the service is lent
the idle worker's core (:mod:`service.prepare_split`), so these run at once there too.
"""

from __future__ import annotations

import os
import threading
from typing import Any, Callable

import torch

__all__ = ["both", "can_run_both", "parallel_enabled", "with_threads"]


def parallel_enabled() -> bool:
    """Whether :func:`both` runs its jobs at once (``A2PM_PARALLEL_IMAGES``, default on)."""
    return os.environ.get("A2PM_PARALLEL_IMAGES", "1").strip().lower() not in ("0", "false", "no")


def can_run_both() -> bool:
    """Whether :func:`both` would run its two jobs at once here (2 torch threads or more)."""
    return torch.get_num_threads() >= 2 and parallel_enabled()


def with_threads(n: int, fn: Callable[[], Any]) -> Any:
    """``fn()`` on ``n`` torch threads in this OS thread, the count before restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn()
    finally:
        torch.set_num_threads(before)


def both(fn0: Callable[[], Any], fn1: Callable[[], Any]) -> tuple[Any, Any]:
    """``(fn0(), fn1())``, computed at once when there are at least 2 torch threads."""
    if not can_run_both():
        return fn0(), fn1()
    each = max(1, torch.get_num_threads() // 2)
    out: dict[str, Any] = {}

    def second() -> None:
        try:
            out["value"] = with_threads(each, fn1)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            out["error"] = exc

    worker = threading.Thread(target=second, name="a2pm-image1", daemon=True)
    worker.start()
    try:
        first = with_threads(each, fn0)
    finally:
        worker.join()
    if "error" in out:
        raise out["error"]
    return first, out["value"]
