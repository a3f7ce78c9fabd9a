"""The server process's memory as ``GET /health`` reports it: resident bytes, and the C heap's
bytes in use and free (glibc's ``mallinfo2``).

The two tell a leak from a heap that only holds memory: ``bench/bench_serve.py soak`` samples
both, and found a heap in use that grew in steps (the pixel path's per-thread buffers, held after
damaged frames that claimed huge sizes; fixed in the core). Without glibc (macOS, musl) the heap's
figures are None.

The server holds glibc's mmap threshold at :data:`SERVE_MMAP_THRESHOLD` (:func:`hold_mmap_threshold`).
By default glibc raises the threshold to the size of each mapped block freed (up to 32 MiB), so
after the first frames a batch's multi-MiB blocks (decoded frames, tensors) come from the threads'
arenas, whose free space then grew by ~2.6 MiB a minute under the soak (RSS +3.8 MiB/min over 20
minutes). Held at 1 MiB they are mapped apart and returned when freed: RSS +0.6 MiB/min at the same
steps/s (90.5 against 90.1); held at 128 KiB (glibc's start) also flat, but 22% fewer steps/s
(``bench/results/serve/soak-heap-2026-12-24.md``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["SERVE_MMAP_THRESHOLD", "heap_usage", "hold_mmap_threshold", "resident_bytes"]

#: Blocks of this many bytes or more are mapped apart, and unmapped when freed, in the server.
SERVE_MMAP_THRESHOLD = 1 << 20
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter (malloc.h)


class _MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2`` (2.33 and later): sizes in bytes, as ``size_t``."""

    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _glibc_function(name: str, restype, argtypes: list):
    """A glibc function by name, or None where the C library has none."""
    library = ctypes.util.find_library("c")
    if library is None:
        return None
    try:
        function = getattr(ctypes.CDLL(library), name)
    except (OSError, AttributeError):
        return None
    function.restype, function.argtypes = restype, argtypes
    return function


_MALLINFO2 = _glibc_function("mallinfo2", _MallInfo2, [])
_MALLOPT = _glibc_function("mallopt", ctypes.c_int, [ctypes.c_int, ctypes.c_int])


def hold_mmap_threshold(threshold: int = SERVE_MMAP_THRESHOLD) -> bool:
    """Holds glibc's mmap threshold at ``threshold`` bytes for the process (no longer raised as
    mapped blocks are freed); False where the C library is not glibc."""
    return _MALLOPT is not None and _MALLOPT(_M_MMAP_THRESHOLD, int(threshold)) == 1


def heap_usage() -> dict[str, int] | None:
    """The C heap in bytes: ``in_use`` (allocated blocks, in every thread's arena and the blocks
    mapped apart), ``mapped`` (of those, the blocks mapped apart) and ``free`` (freed blocks the
    allocator keeps); None without glibc."""
    if _MALLINFO2 is None:
        return None
    info = _MALLINFO2()
    return {"in_use": int(info.uordblks + info.hblkhd), "mapped": int(info.hblkhd), "free": int(info.fordblks)}


def resident_bytes() -> int | None:
    """The process's resident set size, or None where ``/proc`` does not say."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None
