"""The server process's memory as ``GET /health`` reports it: resident bytes, and the C heap's
bytes in use and free (glibc's ``mallinfo2``).

The two tell a leak from a heap that only holds memory: ``bench/bench_serve.py soak`` samples
both, and found a heap in use that grew in steps (the pixel path's per-thread buffers, held after
damaged frames that claimed huge sizes; fixed in the core). Without glibc (macOS, musl) the heap's
figures are None.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["heap_usage", "resident_bytes"]


class _MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2`` (2.33 and later): sizes in bytes, as ``size_t``."""

    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _mallinfo2():
    """glibc's ``mallinfo2``, or None where the C library has none."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        function = ctypes.CDLL(name).mallinfo2
    except (OSError, AttributeError):
        return None
    function.restype, function.argtypes = _MallInfo2, []
    return function


_MALLINFO2 = _mallinfo2()


def heap_usage() -> dict[str, int] | None:
    """The C heap in bytes: ``in_use`` (allocated blocks, in every thread's arena and the blocks
    mapped apart) and ``free`` (freed blocks the allocator keeps); None without glibc."""
    if _MALLINFO2 is None:
        return None
    info = _MALLINFO2()
    return {"in_use": int(info.uordblks + info.hblkhd), "free": int(info.fordblks)}


def resident_bytes() -> int | None:
    """The process's resident set size, or None where ``/proc`` does not say."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None
