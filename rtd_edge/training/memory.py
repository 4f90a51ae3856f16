"""Training's memory: keep the pages a step frees, so that the next step reuses them.

A training step allocates and frees hundreds of megabytes of activations. glibc's malloc serves
every allocation above its mmap threshold (which grows with use, but not past 32 MiB) with a
fresh ``mmap`` and gives it back with ``munmap`` when freed, so the next step's tensors land on
new pages, each faulted in and zeroed by the kernel. With mmap off and the heap never trimmed,
the steps after the first reuse the heap it grew. The faults counted, and what it buys:
benchmarks/train_speed.md.

Only glibc is tuned (``mallopt``); elsewhere the functions do nothing and say so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

# mallopt's parameters, as glibc's malloc.h numbers them.
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_MMAP_MAX = -4

# Freed memory stays in the heap (trimmed only past 2 GiB free at its top), nothing is mmapped.
KEPT = {M_MMAP_MAX: 0, M_TRIM_THRESHOLD: 2**31 - 1}


@functools.cache
def _mallopt():
    """glibc's ``mallopt``, or None where the C library is another."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()
    except (OSError, AttributeError):
        return None
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return libc.mallopt


def _apply(options: dict[int, int]) -> bool:
    mallopt = _mallopt()
    return mallopt is not None and all(mallopt(option, value) == 1 for option, value in options.items())


def keep_freed_memory() -> bool:
    """From now on, this process keeps what it frees for its next allocations (``rtd-edge train``
    calls it; a library caller decides for its own process). False where this is not glibc."""
    return _apply(KEPT)
