"""The robot server's heap: trimming gives freed pages in the middle of the C heap back to the
system (what keeps a soak's resident size flat), at the interval asked, and /health reports it."""

from __future__ import annotations

import ctypes
import ctypes.util
import os

import pytest

from fnav_train.serve.memory import HeapTrimmer, heap_usage

glibc_only = pytest.mark.skipif(heap_usage() is None, reason="the C library is not glibc (no mallinfo2)")


def resident_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@glibc_only
def test_a_trim_gives_back_the_free_pages_between_live_blocks():
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    block = 64 * 1024  # under glibc's mmap threshold: from the heap
    blocks = [libc.malloc(block) for _ in range(2048)]  # 128 MiB
    try:
        for address in blocks:
            ctypes.memset(address, 1, block)  # resident
        kept = blocks[15::16]  # one block in 16 stays live, the last among them: the heap's top cannot shrink
        for address in set(blocks) - set(kept):
            libc.free(address)
        before = resident_bytes()
        freed = heap_usage()["free"]
        assert freed > 100 * 2**20, freed  # freed but kept by the allocator
        now = [0.0]
        trimmer = HeapTrimmer(interval=1.0, clock=lambda: now[0])
        now[0] = 1.0
        assert trimmer.maybe_trim() and trimmer.trims == 1
        assert before - resident_bytes() > 80 * 2**20  # the free pages went back; the live blocks stay
        assert all(ctypes.string_at(address, 4) == b"\x01" * 4 for address in kept)
    finally:
        for address in blocks[15::16]:
            libc.free(address)


@glibc_only
def test_the_trimmer_trims_once_per_interval_and_never_at_zero():
    now = [0.0]
    trimmer = HeapTrimmer(interval=30.0, clock=lambda: now[0])
    assert not trimmer.maybe_trim()  # the interval counts from the start
    now[0] = 29.9
    assert not trimmer.maybe_trim()
    now[0] = 30.0
    assert trimmer.maybe_trim() and not trimmer.maybe_trim()
    now[0] = 61.0
    assert trimmer.maybe_trim() and trimmer.trims == 2
    never = HeapTrimmer(interval=0, clock=lambda: now[0])
    now[0] = 1e9
    assert not never.maybe_trim() and never.trims == 0
    with pytest.raises(ValueError, match="trim interval"):
        HeapTrimmer(interval=-1)


@glibc_only
def test_heap_usage_counts_what_is_allocated():
    before = heap_usage()["in_use"]
    data = bytearray(32 * 2**20)  # mapped apart (over the mmap threshold), still the heap's in-use bytes
    assert heap_usage()["in_use"] - before >= 32 * 2**20
    del data
