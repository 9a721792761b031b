"""Give the C heap's free pages back to the OS (glibc ``malloc_trim``), for a process that runs for hours.

The logger's receive path (Zenoh's threads, numpy buffers, large Python objects) allocates from
glibc's per-thread arenas. Freed there, the memory stays resident unless the arena's top is free:
over an hour the logger's RSS grew in steps while its live data stayed flat (README "Viewing a run
in Rerun", soak). ``malloc_trim(0)`` releases the free pages of every arena (``madvise``), which
costs about a millisecond here; on a C library without it (musl, macOS) this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time


def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        return None
    if trim is not None:
        trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_TRIM = _malloc_trim()


def release_free_heap() -> float | None:
    """Return the C heap's free pages to the OS; the seconds it took, None where unsupported."""
    if _TRIM is None:
        return None
    t0 = time.perf_counter()
    _TRIM(0)
    return time.perf_counter() - t0
