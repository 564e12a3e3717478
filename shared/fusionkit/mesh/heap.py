"""Giving freed heap memory back to the system: glibc's ``malloc_trim``.

glibc returns a freed block to the system only when it lies at the top of its heap, or was
mapped on its own; the blocks a periodic computation frees in between (the registrar's solve:
copies of its clouds and the temporaries of the fit, tens of MB each second) stay resident and
are reused only for requests of their size, so the service's resident memory drifts up to its
worst interleaving. ``malloc_trim(0)`` hands every free page of every arena back
(``madvise(MADV_DONTNEED)``); measured here on the registrar's solve of six full clouds it keeps
the resident memory at what the state needs (147 MB) instead of 152-177 MB, at 0.2-3 ms a call.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable

__all__ = ["heap_trimmer"]


def heap_trimmer() -> Callable[[], bool]:
    """A function that gives the free heap back to the system and says whether any was
    (glibc's ``malloc_trim(0)``); on a C library without it (musl, macOS) one that does
    nothing and returns False."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return lambda: False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: bool(trim(0))
