"""The process's memory allocator, set for big short-lived tensors.

glibc's malloc serves every block over 32 MB with a fresh ``mmap`` and hands it back with ``munmap``
when freed, so each N×d temporary of a paper-grid sub-step (128 MB at 10.7M particles) is new
memory whose every page faults in on first touch (tests/test_allocator.py counts the faults).
:func:`keep_freed_memory` makes malloc
serve large blocks from its heap and keep up to :data:`KEEP_BYTES` of freed memory there for the
next request. The price is a resident size that stays near the run's peak instead of falling
between sub-steps. The numbers are the same either way (``bench/allocator_bench.py`` checks the
frames byte for byte and times both).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import platform

#: mallopt's parameters (glibc's malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
#: freed memory kept in the heap before malloc returns it to the system (mallopt takes an int)
KEEP_BYTES = 2**31 - 1


def keep_freed_memory() -> bool:
    """Serve large blocks from the heap and keep freed ones there (glibc only). Returns whether it was set;
    elsewhere (musl, macOS, Windows) the allocator is left as it is."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success
    return mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, KEEP_BYTES) == 1
