"""``--backend auto`` by measurement: which backend and precision run an ONNX model fastest on this CPU.

The first time a model file is opened with ``--backend auto`` on a CPU, each candidate (every
installed ONNX backend, in each precision it computes natively here, that can run the model: not
OpenVINO's bfloat16 for an int8 graph alone) is opened and timed on a synthetic pair at the model's
input size: its pair and its goal-cached path, a few runs each in turns, medians compared by their
sum. The choice is cached in ``$RTD_EDGE_CACHE`` (default ``$XDG_CACHE_HOME/rtd-edge``, else
``~/.cache/rtd-edge``) as one JSON file per
(CPU, its speed features and cores, threads, model content, installed backend versions), written
atomically, so two processes starting at once both end with a whole file; a file that does not
parse is measured again and replaced. ``RTD_EDGE_AUTO=rule`` skips the measurement for the fixed
rule (OpenVINO where installed, in its fastest native precision; else ONNX Runtime).
Torch-free: the robot's runtime runs it.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "rtd-edge-auto/1"
# Enough runs, in blocks that each start with an untimed call, that the first call of a block does not pay
# for the previous backend's threads and caches (benchmarks/results.md: what fewer runs chose).
RUNS = 15         # timed runs per candidate and path, after WARMUP
WARMUP = 3
ROUNDS = 3        # the runs in blocks taken in turn (runtime/timing.py), as rtd-edge bench does


@dataclass
class AutoChoice:
    backend: str
    precision: str
    how: str                                   # "measured", "cached", "rule" or "only"
    timings_ms: dict[str, list[float]] = field(default_factory=dict)   # "backend precision" -> [pair, cached]
    cache_file: str | None = None

    def reason(self) -> str:
        """One line: what auto runs and why."""
        if self.how in ("rule", "only"):
            why = "the fixed rule: RTD_EDGE_AUTO=rule" if self.how == "rule" else "the only ONNX backend installed"
            return f"auto runs {self.backend} {self.precision} ({why})"
        figures = ", ".join(f"{name} {pair:.1f} / {cached:.1f}" for name, (pair, cached) in self.timings_ms.items())
        when = "measured now" if self.how == "measured" else f"measured earlier, cached in {self.cache_file}"
        return (f"auto runs {self.backend} {self.precision}: the fastest pair + goal-cached p50 here "
                f"({figures} ms; {when})")


def cache_folder() -> Path:
    if os.environ.get("RTD_EDGE_CACHE"):
        return Path(os.environ["RTD_EDGE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rtd-edge"


def candidates() -> list[tuple[str, str]]:
    """(backend, precision) of every installed ONNX backend, in each precision it computes natively here."""
    from rtd_edge.model_files import ONNX
    from rtd_edge.runtime.backends import BACKENDS, installed

    found = []
    for backend in BACKENDS.values():
        if backend.reads == ONNX and installed(backend.name):
            native = backend.native_precisions()
            found += [(backend.name, p) for p in backend.precisions if p in native]
    return found


def cache_key(path: Path, threads: int | None) -> str:
    """What the measurement depends on: the CPU, the threads, the model's bytes, the backends' versions."""
    from importlib import metadata

    from rtd_edge.contract import goal_cache_paths
    from rtd_edge.input_files import sha256_of
    from rtd_edge.model_files import ONNX
    from rtd_edge.runtime.backends import BACKENDS
    from rtd_edge.runtime.cpu import cpu_features, cpu_model, physical_cores

    digest = hashlib.sha256()
    for file in (path, *goal_cache_paths(path)):
        if file.is_file():
            digest.update(sha256_of(file).encode())
    versions = {}
    for package in (b.library for b in BACKENDS.values() if b.reads == ONNX):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    identity = {"cpu": cpu_model(), "features": cpu_features(), "cores": physical_cores(), "threads": threads,
                "model": digest.hexdigest(), "versions": versions, "format": FORMAT}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]


def read_cached(file: Path, allowed: list[tuple[str, str]]) -> AutoChoice | None:
    """The cached choice, or None where there is none, it does not parse, or it names no candidate now."""
    try:
        record = json.loads(file.read_text())
        choice = AutoChoice(**{k: record[k] for k in ("backend", "precision", "timings_ms")}, how="cached",
                            cache_file=str(file))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    whole = record.get("format") == FORMAT and _are_timings(choice.timings_ms)
    return choice if whole and (choice.backend, choice.precision) in allowed else None


def _are_timings(timings) -> bool:
    """Whether ``timings`` is what ``measure`` records: "backend precision" -> [pair ms, cached ms]."""
    def milliseconds(value) -> bool:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(timings, dict) and all(isinstance(pair, list) and len(pair) == 2 and all(map(milliseconds, pair))
                                             for pair in timings.values())


def write_cached(file: Path, choice: AutoChoice) -> None:
    """Atomically (a temporary file in the same folder, then a rename); a cache that cannot be written is
    no failure: the next process measures again."""
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, prefix=".auto-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"format": FORMAT, **{k: v for k, v in asdict(choice).items() if k not in ("how", "cache_file")}},
                      f, indent=1)
        os.replace(tmp, file)
    except OSError:
        try:
            os.unlink(tmp)
        except (OSError, UnboundLocalError):
            pass


def measure(path: Path, threads: int | None, options: list[tuple[str, str]]) -> dict[str, list[float]]:
    """Median ms of each candidate's pair and goal-cached path on a synthetic pair at the model's size."""
    from rtd_edge.runtime.backends import BACKENDS
    from rtd_edge.runtime.timing import time_interleaved

    detectors = {f"{b} {p}": BACKENDS[b].open(path, threads, p) for b, p in options}
    first = next(iter(detectors.values()))
    height, width = first.info.input_size
    rng = np.random.default_rng(0)
    goal = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    current = goal.copy()
    moved = current[height // 4: height // 2, width // 4: width // 2]
    moved[...] = 255 - moved   # a changed patch, so decision and regions have work as in real use
    calls = []
    for detector in detectors.values():
        features = detector.encode_goal(goal) if detector.caches_goals else goal
        calls += [lambda d=detector: d.detect(goal, current), lambda d=detector, f=features: d.detect(f, current)]
    stats = time_interleaved(calls, RUNS, WARMUP, rounds=ROUNDS)
    return {name: [pair.p50_ms, cached.p50_ms] for name, pair, cached in zip(detectors, stats[0::2], stats[1::2])}


def fixed_rule(options: list[tuple[str, str]] | None = None) -> tuple[str, str]:
    """backends.choose's rule among ``options`` (default: every candidate): the backend of the lowest rank
    (OpenVINO where installed, else ONNX Runtime), in its fastest native precision."""
    from rtd_edge.runtime.backends import BACKENDS

    def order(option: tuple[str, str]) -> tuple[int, int]:
        backend = BACKENDS[option[0]]
        return backend.rank, backend.native_precisions().index(option[1])
    return min(options or candidates(), key=order)


def auto_choice(path: Path, threads: int | None) -> AutoChoice:
    """What ``--backend auto`` runs the ONNX model ``path`` on (see the module's docstring)."""
    from rtd_edge.runtime.backends import BACKENDS

    installed = candidates()
    if not installed:
        from rtd_edge.errors import InputError

        raise InputError(f"{path}: no ONNX backend is installed (pip install rtd-edge)")
    # Not those that cannot run this graph (OpenVINO's bfloat16 an int8 graph alone); none left: the first
    # is chosen and says why when it opens.
    options = [option for option in installed if BACKENDS[option[0]].cannot_run(path, option[1]) is None] or installed
    if os.environ.get("RTD_EDGE_AUTO") == "rule" or len(installed) == 1:
        return AutoChoice(*fixed_rule(options), how="rule" if len(installed) > 1 else "only")
    file = cache_folder() / f"{cache_key(path, threads)}.json"
    cached = read_cached(file, options)
    if cached is not None:
        return cached
    if sys.stderr.isatty():   # a person waiting: say why the first run takes seconds longer
        print(f"rtd-edge: timing {', '.join(' '.join(o) for o in options)} on {path.name} to choose --backend auto "
              f"(once per CPU and model; cached in {file.parent})", file=sys.stderr)
    timings = measure(path, threads, options)
    best = min(timings, key=lambda name: sum(timings[name]))
    backend, precision = best.split(" ")
    choice = AutoChoice(backend, precision, "measured", timings, str(file))
    write_cached(file, choice)
    return choice
