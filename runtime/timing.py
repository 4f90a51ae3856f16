"""Timing calls side by side: each call repeated in blocks taken in turn, then its percentiles; and how
much of the CPUs other processes took meanwhile.

``rtd-edge bench``, the benchmarks and ``--backend auto``'s measurement (runtime/auto.py) all time
this way, torch-free.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class Stats:
    p50_ms: float
    p90_ms: float
    p99_ms: float
    mean_ms: float
    pairs_per_s: float
    runs: int


ROUNDS = 5  # blocks per configuration, taken in turn (see time_interleaved)


def _stats(ms: np.ndarray) -> Stats:
    return Stats(float(np.percentile(ms, 50)), float(np.percentile(ms, 90)), float(np.percentile(ms, 99)),
                 float(ms.mean()), float(1e3 / np.median(ms)), len(ms))


def time_interleaved(fns: list[Callable[[], object]], runs: int, warmup: int = 3,
                     rounds: int = ROUNDS, after_call: Callable[[], object] = lambda: None,
                     after_round: Callable[[int, int], object] = lambda done, rounds: None) -> list[Stats]:
    """Time each call ``runs`` times, in ``rounds`` blocks taken in turn (fn 1, fn 2, ..., fn 1, ...).

    On a shared machine a burst of load then slows one block of each configuration at most,
    not all of one configuration's runs, so medians measured side by side stay comparable.
    Each block is consecutive calls of one configuration, after one untimed call: the previous
    block's backend may keep its threads spinning after its calls (OpenMP, onnxruntime) and has
    pushed this one's weights out of the caches, which a robot running one model never pays.
    ``after_call`` runs after each timed call and warm-up, outside the timed span (a progress bar's
    update); ``after_round(done, rounds)`` after each round of blocks (a progress line).
    """
    for fn in fns:
        for _ in range(warmup):
            fn()
            after_call()
    rounds = max(1, min(rounds, runs))
    blocks = [len(b) for b in np.array_split(np.arange(runs), rounds)]
    times: list[list[float]] = [[] for _ in fns]
    for done, size in enumerate(blocks, start=1):
        for fn, samples in zip(fns, times):
            fn()   # the block's untimed first call (see above)
            for _ in range(size):
                start = time.perf_counter()
                fn()
                samples.append(time.perf_counter() - start)
                after_call()
        after_round(done, len(blocks))
    return [_stats(np.asarray(samples) * 1e3) for samples in times]


@dataclass(frozen=True)
class CpuTimes:
    """A reading of CPU time: the busy seconds of the CPUs this process may use (every process's, from
    /proc/stat, the hypervisor's steal included), this process's own, and the wall clock."""

    busy_s: float
    own_s: float
    wall_s: float
    cpus: int


def read_cpu_times(stat: str = "/proc/stat") -> CpuTimes | None:
    """Now's CpuTimes; None where the system does not say (no /proc/stat, no affinity or rusage)."""
    try:
        import resource

        allowed = os.sched_getaffinity(0)
        ticks = os.sysconf("SC_CLK_TCK")
        busy = 0
        with open(stat) as f:
            for line in f:
                name, *counters = line.split()
                if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in allowed:
                    user, nice, system, _idle, _iowait, irq, softirq, steal = map(int, counters[:8])
                    busy += user + nice + system + irq + softirq + steal
        usage = resource.getrusage(resource.RUSAGE_SELF)
    except (ImportError, OSError, ValueError, AttributeError):
        return None
    return CpuTimes(busy / ticks, usage.ru_utime + usage.ru_stime, time.monotonic(), len(allowed))


def others_share(before: CpuTimes | None, after: CpuTimes | None) -> float | None:
    """The share of the CPUs' time between two readings that other processes took: 0 when the CPUs were
    this process's or idle, 1 when others kept them all busy; None where unknown. (In a container whose
    CPUs the host shares, the host's other tenants count as others.)"""
    if before is None or after is None or after.wall_s <= before.wall_s or not after.cpus:
        return None
    others = (after.busy_s - before.busy_s) - (after.own_s - before.own_s)
    return min(1.0, max(0.0, others / ((after.wall_s - before.wall_s) * after.cpus)))
