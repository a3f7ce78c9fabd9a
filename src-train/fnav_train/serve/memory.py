"""The server process's heap: what the C allocator holds, and giving its free pages back.

A server that answers batches of many shapes (batch sizes, prompt lengths, frame sizes) leaves
the C heap fragmented: glibc keeps the freed memory between live blocks and the resident size
climbs in steps while the memory in use does not (``bench/bench_serve.py soak`` measured both).
``malloc_trim(0)`` returns every free page inside the heap to the kernel, so the resident size
follows the memory in use; the model thread calls it between batches every ``interval`` seconds.
Without glibc (macOS, musl) both are unavailable and nothing is trimmed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import threading
import time
from collections.abc import Callable

__all__ = ["DEFAULT_TRIM_INTERVAL", "HeapTrimmer", "heap_usage"]

#: Seconds between two trims of the heap (a trim of ~1 GiB takes a few milliseconds).
DEFAULT_TRIM_INTERVAL = 30.0


class _MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2`` (2.33 and later): sizes in bytes, as ``size_t``."""

    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _glibc():
    """The C library when it is glibc with ``mallinfo2`` and ``malloc_trim``, else None."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
        mallinfo2, trim = libc.mallinfo2, libc.malloc_trim
    except (OSError, AttributeError):
        return None
    mallinfo2.restype, mallinfo2.argtypes = _MallInfo2, []
    trim.restype, trim.argtypes = ctypes.c_int, [ctypes.c_size_t]
    return libc


_LIBC = _glibc()


def heap_usage() -> dict[str, int] | None:
    """The C heap in bytes: ``in_use`` (allocated blocks, the main heap's and the other threads'
    arenas and the blocks mapped apart), ``free`` (freed blocks the allocator keeps, resident or
    not); None without glibc."""
    if _LIBC is None:
        return None
    info = _LIBC.mallinfo2()
    return {"in_use": int(info.uordblks + info.hblkhd), "free": int(info.fordblks)}


class HeapTrimmer:
    """Gives the heap's free pages back every ``interval`` seconds (0: never), when
    :meth:`maybe_trim` is called (by the model thread, between batches)."""

    def __init__(self, interval: float = DEFAULT_TRIM_INTERVAL, clock: Callable[[], float] = time.monotonic):
        if not interval >= 0:
            raise ValueError(f"the heap trim interval must be >= 0 seconds, got {interval}")
        self.interval = float(interval)
        self.clock = clock
        self.trims = 0
        self._last = clock()
        self._lock = threading.Lock()

    @property
    def available(self) -> bool:
        return _LIBC is not None

    def maybe_trim(self) -> bool:
        """Trims if the interval has passed since the last trim; whether it did."""
        if not self.interval or _LIBC is None:
            return False
        now = self.clock()
        with self._lock:
            if now - self._last < self.interval:
                return False
            self._last = now
            self.trims += 1
        _LIBC.malloc_trim(0)
        return True
