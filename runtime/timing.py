"""Timing calls side by side: each call repeated in blocks taken in turn, then its percentiles.

``rtd-edge bench``, the benchmarks and ``--backend auto``'s measurement (runtime/auto.py) all time
this way, torch-free.
"""

from __future__ import annotations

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
                     rounds: int = ROUNDS, after_call: Callable[[], object] = lambda: None) -> list[Stats]:
    """Time each call ``runs`` times, in ``rounds`` blocks taken in turn (fn 1, fn 2, ..., fn 1, ...).

    On a shared machine a burst of load then slows one block of each configuration at most,
    not all of one configuration's runs, so medians measured side by side stay comparable.
    Each block is consecutive calls of one configuration, after one untimed call: the previous
    block's backend may keep its threads spinning after its calls (OpenMP, onnxruntime) and has
    pushed this one's weights out of the caches, which a robot running one model never pays.
    ``after_call`` runs after each timed call and warm-up, outside the timed span (a progress bar's
    update).
    """
    for fn in fns:
        for _ in range(warmup):
            fn()
            after_call()
    rounds = max(1, min(rounds, runs))
    blocks = [len(b) for b in np.array_split(np.arange(runs), rounds)]
    times: list[list[float]] = [[] for _ in fns]
    for size in blocks:
        for fn, samples in zip(fns, times):
            fn()   # the block's untimed first call (see above)
            for _ in range(size):
                start = time.perf_counter()
                fn()
                samples.append(time.perf_counter() - start)
                after_call()
    return [_stats(np.asarray(samples) * 1e3) for samples in times]
