"""glibc's malloc told to keep freed memory: the searches' numpy temporaries then stop page-faulting.

A cell search or branch and bound allocates and frees arrays of 0.1-2 MB thousands of
times a second. glibc serves them from the heap, but returns the heap's free top to the
system whenever it exceeds ``M_TRIM_THRESHOLD``, and its dynamic thresholds keep that
limit near the size of the largest array freed so far, so the next round of temporaries
faults its pages in again, zero-filled by the kernel. :func:`keep_freed_memory` fixes the
two thresholds (``mallopt``): arrays below 16 MiB come from the heap, and up to 64 MiB of
freed memory stays mapped for the next allocation. The numbers computed are the same;
only the system time of the page faults goes (benchmarks/README.md, "Design
measurements").

The setting is the process's, so it is made once, at the first search, and never undone.
It is skipped off glibc, when ``MILPREACH_MALLOC=system`` (the system's defaults kept),
and when the environment already sets glibc's own ``MALLOC_TRIM_THRESHOLD_``,
``MALLOC_MMAP_THRESHOLD_`` or ``GLIBC_TUNABLES`` (the user's choice wins).
"""

from __future__ import annotations

import ctypes
import os
import platform
import threading

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "keep_freed_memory"]

# mallopt's parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

# Allocations below this come from the heap, not from their own mapping (glibc caps it at
# 32 MiB on 64-bit systems).
MMAP_THRESHOLD = 16 * 1024 * 1024
# Free memory at the heap's top is returned to the system only beyond this.
TRIM_THRESHOLD = 64 * 1024 * 1024

_USER_SETTINGS = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "GLIBC_TUNABLES")
_lock = threading.Lock()
_outcome: str | None = None


def keep_freed_memory() -> str:
    """Fix glibc's trim and mmap thresholds for this process, once; returns what was done.

    ``"set"`` (this call or an earlier one set them), or ``"skipped: <reason>"``: not
    glibc, ``MILPREACH_MALLOC=system``, the environment's own malloc settings, or a
    ``mallopt`` that refused. Safe to call from any thread, any number of times.
    """
    global _outcome
    with _lock:
        if _outcome is None:
            _outcome = _apply()
        return _outcome


def _apply() -> str:
    if os.environ.get("MILPREACH_MALLOC", "").strip().lower() == "system":
        return "skipped: MILPREACH_MALLOC=system"
    user = [name for name in _USER_SETTINGS if name in os.environ]
    if user:
        return f"skipped: the environment sets {', '.join(user)}"
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return "skipped: not glibc"
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return "skipped: no mallopt"
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success. Both are set: setting either one stops glibc adjusting
    # the other, and the trim threshold alone faulted more than glibc's defaults
    if mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) != 1 or mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) != 1:
        return "skipped: mallopt refused"
    return "set"
