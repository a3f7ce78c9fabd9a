"""What the robot server's /health says of its memory: the C heap in use follows what is
allocated (the soak tells a leak from a heap that only holds memory by it)."""

from __future__ import annotations

import pytest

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
