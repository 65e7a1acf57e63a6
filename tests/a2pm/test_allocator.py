"""a2pm.allocator: glibc keeps large blocks in its heap and freed ones for reuse.

Each case runs in a fresh process (the allocator's state is process-wide) and reads
glibc's own counters (mallinfo2): a 16 MB block mapped on its own or carved from
the heap, and how much freed heap top stays for reuse.  The time this saves is a
benchmark's figure (issue 13's note), not a test's.
"""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")

PROBE = r"""
import ctypes, json, sys
from a2pm import allocator
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
tuned = allocator.tune()
again = allocator.tune()
before = libc.mallinfo2().hblks            # blocks mapped on their own
block = libc.malloc(16 << 20)
mapped = libc.mallinfo2().hblks - before
libc.free(block)
blocks = [libc.malloc(8 << 20) for _ in range(12)]  # ~100 MB of heap, freed again
for b in reversed(blocks):
    libc.free(b)
kept = libc.mallinfo2().keepcost           # freed heap top not given back to the kernel
print(json.dumps({"tuned": tuned, "again": again, "mapped": mapped, "kept_mb": kept >> 20}))
"""


def _probe(**env) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         env={**os.environ, **env}, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_tuned_allocator_keeps_large_blocks_in_the_heap():
    tuned = _probe()
    assert tuned["tuned"] is True and tuned["again"] is True
    assert tuned["mapped"] == 0, tuned        # 16 MB < the 32 MB threshold: from the heap
    assert tuned["kept_mb"] >= 90, tuned      # ~100 MB freed, under the 512 MB trim threshold


def test_opt_out_leaves_glibc_defaults():
    stock = _probe(A2PM_MALLOC_TUNING="0")
    assert stock["tuned"] is False and stock["again"] is False
    assert stock["mapped"] == 1, stock        # glibc's 128 KiB start: mapped on its own
    assert stock["kept_mb"] < 90, stock       # trimmed back to the kernel
