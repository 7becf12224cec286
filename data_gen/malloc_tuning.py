"""glibc malloc settings of a generator worker: undo what Dask's nanny sets.

The file bytes never depend on these settings; they only change how fast a worker runs.
"""

from __future__ import annotations

import ctypes
import os
import sys

MALLOC_MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest dynamic mmap threshold on 64-bit: its steady state
MALLOC_TRIM_THRESHOLD_BYTES = 64 << 20  # glibc keeps trim = 2 x mmap threshold when it adjusts them itself
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers (glibc malloc.h)
_MALLOC_FIXED = False


def restore_malloc_thresholds() -> bool:
    """Undo ``MALLOC_TRIM_THRESHOLD_`` in this process (glibc only); True if it did.

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``. Setting it disables
    glibc's dynamic mmap threshold, so every array above 128 KiB (ray chunks, per-pixel layers)
    becomes a fresh ``mmap``: many times the page faults, and markedly more CPU per frame. This
    sets the values glibc's own adjustment converges to (``MALLOC_MMAP_THRESHOLD_BYTES``,
    ``MALLOC_TRIM_THRESHOLD_BYTES``) once per process; the file bytes do not depend on it.
    """
    global _MALLOC_FIXED
    if _MALLOC_FIXED or "MALLOC_TRIM_THRESHOLD_" not in os.environ or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD_BYTES) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD_BYTES) == 1 and ok
    except (OSError, AttributeError):
        return False
    _MALLOC_FIXED = ok
    return ok


__all__ = ["MALLOC_MMAP_THRESHOLD_BYTES", "MALLOC_TRIM_THRESHOLD_BYTES", "restore_malloc_thresholds"]
