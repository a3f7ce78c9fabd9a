"""What the robot server's /health says of its memory: the C heap in use follows what is
allocated (the soak tells a leak from a heap that only holds memory by it)."""

from __future__ import annotations

import pytest

import json
import subprocess
import sys

from fnav_train.serve.memory import heap_usage, resident_bytes


@pytest.mark.skipif(heap_usage() is None, reason="the C library is not glibc (no mallinfo2)")
def test_heap_usage_counts_what_is_allocated_and_freed():
    before = heap_usage()["in_use"]
    data = bytearray(32 * 2**20)  # mapped apart (over the mmap threshold): still the heap's, in use
    assert heap_usage()["in_use"] - before >= 32 * 2**20
    del data
    assert heap_usage()["in_use"] - before < 2**20


def test_resident_bytes_grow_with_touched_memory():
    before = resident_bytes()
    if before is None:
        pytest.skip("no /proc/self/statm")
    data = bytearray(b"\x01" * (64 * 2**20))  # written: resident
    assert resident_bytes() - before > 48 * 2**20
    del data


#: Run in a fresh interpreter: in a process whose arenas already hold free chunks (the suite's), a
#: block is cut from those whatever the threshold, so the probe needs a clean heap.
_PROBE = """
import ctypes, ctypes.util, json, sys
from fnav_train.serve.memory import SERVE_MMAP_THRESHOLD, heap_usage, hold_mmap_threshold
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.restype, libc.free.argtypes = None, [ctypes.c_void_p]
held = sys.argv[1] == "held" and hold_mmap_threshold()
size, mapped_apart, returned = 4 * SERVE_MMAP_THRESHOLD, [], []
for _ in range(3):
    before = heap_usage()["mapped"]
    block = libc.malloc(size)
    mapped_apart.append(heap_usage()["mapped"] - before >= size)
    libc.free(block)
    returned.append(heap_usage()["mapped"] - before < SERVE_MMAP_THRESHOLD)
print(json.dumps({"held": held, "mapped_apart": mapped_apart, "returned": returned}))
"""


def _probe(mode: str) -> dict:
    done = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.mark.skipif(heap_usage() is None, reason="the C library is not glibc (no mallinfo2, mallopt)")
def test_a_held_mmap_threshold_maps_a_block_apart_again_after_one_is_freed():
    """Unheld, glibc raises its threshold to a freed mapped block's size, and the next block of
    that size comes from an arena (whose free space the soak saw grow); held, it is mapped apart
    every time, and unmapped when freed."""
    unheld = _probe("unheld")
    assert unheld["mapped_apart"] == [True, False, False]  # what holding it is for
    held = _probe("held")
    assert held == {"held": True, "mapped_apart": [True, True, True], "returned": [True, True, True]}
