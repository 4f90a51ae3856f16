"""keep_freed_memory: a freed tensor's pages stay with the process, for its next allocations; the
training-speed benchmark's return_freed_memory (its replay of glibc's own rule) gives them back.

Each check runs in a fresh interpreter: what a heap does with a free depends on what it already
holds, and the heap's behaviour is process-wide.
"""

import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")

BIG = 64 * 2**20       # bytes: above any mmap threshold glibc's own rule picks (32 MiB at most)

KEPT_AFTER_FREE = f"""
import os, sys, torch
if sys.argv[1] == "keep":
    from rtd_edge.training.memory import keep_freed_memory as set_heap
else:
    from rtd_edge.benchmarks.train_speed import return_freed_memory as set_heap
assert set_heap()
resident = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
t = torch.empty({BIG // 4})
t.fill_(1.0)                       # every page touched
before = resident()
del t
print({BIG} - (before - resident()))
"""


def kept_after_freeing_a_big_tensor(mode: str) -> int:
    run = subprocess.run([sys.executable, "-c", KEPT_AFTER_FREE, mode], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return int(run.stdout)


def test_a_kept_heap_holds_on_to_a_freed_tensors_pages():
    assert kept_after_freeing_a_big_tensor("keep") > 0.9 * BIG


def test_the_benchmarks_replay_of_glibcs_own_rule_gives_a_freed_tensors_pages_back():
    assert kept_after_freeing_a_big_tensor("return") < 0.1 * BIG
