"""What the robot server's /health says of its memory: the C heap in use follows what is
allocated (the soak tells a leak from a heap that only holds memory by it)."""

from __future__ import annotations

import pytest

import ctypes
import ctypes.util

from fnav_train.serve.memory import SERVE_MMAP_THRESHOLD, heap_usage, hold_mmap_threshold, resident_bytes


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


@pytest.mark.skipif(heap_usage() is None, reason="the C library is not glibc (no mallinfo2, mallopt)")
def test_a_held_mmap_threshold_maps_a_block_apart_again_after_one_is_freed():
    """Unheld, glibc raises its threshold to a freed mapped block's size, and the next block of
    that size comes from an arena (whose free space the soak saw grow); held, it is mapped apart
    again, and unmapped when freed."""
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.restype, libc.free.argtypes = None, [ctypes.c_void_p]
    size = 4 * SERVE_MMAP_THRESHOLD
    assert hold_mmap_threshold()
    for _ in range(3):  # the first free would have raised an unheld threshold
        before = heap_usage()["mapped"]
        block = libc.malloc(size)
        assert block
        try:
            assert heap_usage()["mapped"] - before >= size
        finally:
            libc.free(block)
        assert heap_usage()["mapped"] - before < SERVE_MMAP_THRESHOLD
