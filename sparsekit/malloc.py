"""Keep freed memory in the process instead of handing it back to the kernel after each forward.

A forward allocates its activations afresh and frees them at its end. glibc's malloc serves a
block above its mmap threshold (128 KiB, raised as such blocks are freed, to at most 32 MiB)
straight from the kernel and unmaps it when freed, and gives the top of its heap back once more
than its trim threshold is free there. So every forward page-faults its activations in again:
on the benchmark preset's dense forward, about 130,000 minor faults (500 MiB) and a tenth of
its time; on the tiny preset's training step, about 8%. `keep_freed_memory` raises both
thresholds as far as glibc allows (what `MALLOC_MMAP_THRESHOLD_` and `MALLOC_TRIM_THRESHOLD_`
would do), as PyTorch's CPU performance guides do by preloading jemalloc or tcmalloc. The
process keeps its peak heap, which the next forward would take again anyway.
"""

from __future__ import annotations

import ctypes
import os
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's ceiling on 64-bit: 4 MiB * sizeof(long)
TRIM_THRESHOLD = 2**31 - 1  # the largest an int parameter takes
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed blocks for reuse; True if it now does. Does nothing
    (False) off Linux, with another C library, or where the environment sets either threshold
    itself."""
    if not sys.platform.startswith("linux") or any(k in os.environ for k in USER_SETTINGS):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library this process runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # glibc returns 1 on success; musl's stub returns 0 for every parameter.
    mmap_set = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
    trim_set = mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return mmap_set and trim_set


__all__ = ["keep_freed_memory"]
