"""keep_freed_memory: a freed tensor's pages stay with the process, for its next allocations."""

import os
import platform

import pytest
import torch

from rtd_edge import heap

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")

BIG = 64 * 2**20       # bytes: above any mmap threshold glibc's own rule picks (32 MiB at most)


def resident_bytes() -> int:
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def kept_after_freeing_a_big_tensor() -> int:
    t = torch.empty(BIG // 4)
    t.fill_(1.0)                   # every page touched
    before = resident_bytes()
    del t
    return BIG - (before - resident_bytes())


@pytest.fixture
def restored_heap():
    yield
    assert heap.return_freed_memory()


def test_a_kept_heap_holds_on_to_a_freed_tensors_pages(restored_heap):
    assert heap.keep_freed_memory()
    assert kept_after_freeing_a_big_tensor() > 0.9 * BIG


def test_glibcs_own_behaviour_gives_a_freed_tensors_pages_back(restored_heap):
    assert heap.return_freed_memory()
    assert kept_after_freeing_a_big_tensor() < 0.1 * BIG
