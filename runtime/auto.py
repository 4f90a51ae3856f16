"""``--backend auto`` by measurement: which backend and precision run an ONNX model fastest on this CPU.

The first time a model file is opened with ``--backend auto`` on a CPU, each candidate (every
installed ONNX backend, in each precision it computes natively here, that can run the model: not
OpenVINO's bfloat16 for an int8 graph alone) is opened and timed on a synthetic pair at the model's
input size: its pair and its goal-cached path, a few runs each in turns, medians compared by their
sum. The first measurement is announced on stderr, with how long it takes.

A busy machine (a robot's first start, while it boots) can invert the order: backends suffer unequally
from other processes' load. So the measurement also reads how much of the CPUs other processes took
while it ran (/proc/stat against this process's own CPU time) and how uneven its runs were. A busy or
uneven measurement makes a provisional choice: the fixed rule's (below) unless the fastest beat it by a
clear margin, measured again at the next start, up to MEASUREMENTS times, the quietest measurement kept;
the first quiet one makes the choice for good. ``rtd-edge bench --auto`` measures again on demand.

The choice is cached in ``$RTD_EDGE_CACHE`` (default ``$XDG_CACHE_HOME/rtd-edge``, else
``~/.cache/rtd-edge``) as one JSON file per
(CPU, its speed features and cores, threads, model content, installed backend versions), written
atomically; of two processes starting at once, the second waits for the first's measurement and reads
its choice; a file that does not parse is measured again and replaced. ``RTD_EDGE_AUTO=rule`` skips the
measurement for the fixed rule (OpenVINO where installed, in its fastest native precision; else ONNX Runtime).
Torch-free: the robot's runtime runs it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from rtd_edge.runtime.backends import registry   # its names looked up at each call: tests pretend with them

FORMAT = "rtd-edge-auto/2"   # 2: provisional choices; a cache of 1 may hold a busy start's choice, so is measured again
# Enough runs, in blocks that each start with an untimed call, that the first call of a block does not pay
# for the previous backend's threads and caches (benchmarks/results.md: what fewer runs chose).
RUNS = 15         # timed runs per candidate and path, after WARMUP
WARMUP = 3
ROUNDS = 3        # the runs in blocks taken in turn (runtime/timing.py), as rtd-edge bench does
# A measurement is busy where other processes took more than BUSY_SHARE of the CPUs while it ran, uneven where
# any candidate's p90 exceeded its p50 UNEVEN_SPREAD times (bursts of load); either makes its choice provisional.
BUSY_SHARE = 0.25
UNEVEN_SPREAD = 1.5
CLEAR_MARGIN = 1.5   # a provisional choice departs from the fixed rule for a candidate this many times faster
MEASUREMENTS = 3     # a provisional choice is measured again at later starts, this many measurements at most


@dataclass(frozen=True)
class Measurement:
    timings_ms: dict[str, list[float]]   # "backend precision" -> [pair p50, goal-cached p50]
    others_share: float | None           # of the CPUs' time, what other processes took meanwhile (None: unknown)
    spread: float                        # the largest p90 / p50 of any candidate's path

    @property
    def quiet(self) -> bool:
        return (self.others_share or 0.0) <= BUSY_SHARE and self.spread <= UNEVEN_SPREAD

    def pick(self, rule: tuple[str, str]) -> str:
        """The fastest candidate; on a busy or uneven measurement the fixed rule's ``rule`` unless the fastest
        beat it by CLEAR_MARGIN."""
        fastest = min(self.timings_ms, key=lambda name: sum(self.timings_ms[name]))
        prior = " ".join(rule)
        if self.quiet or prior not in self.timings_ms:
            return fastest
        return fastest if sum(self.timings_ms[fastest]) * CLEAR_MARGIN <= sum(self.timings_ms[prior]) else prior


@dataclass
class AutoChoice:
    backend: str
    precision: str
    how: str                                   # "measured", "cached", "rule" or "only"
    timings_ms: dict[str, list[float]] = field(default_factory=dict)   # "backend precision" -> [pair, cached]
    cache_file: str | None = None
    provisional: bool = False                  # measured on busy or uneven CPUs: measured again at a later start
    measurements: int = 1                      # how many measurements this choice has seen (provisional ones)
    others_share: float | None = None          # the kept measurement's (see Measurement)
    spread: float = 1.0

    def reason(self, runs_on: str | None = None) -> str:
        """One line: what auto runs and why; ``runs_on``: what that computes in, where the caller knows (an int8
        graph on the backend asked for float32 computes in int8)."""
        runs_on = runs_on or f"{self.backend} {self.precision}"
        if self.how in ("rule", "only"):
            why = "the fixed rule: RTD_EDGE_AUTO=rule" if self.how == "rule" else "the only ONNX backend installed"
            return f"auto runs {runs_on} ({why})"
        figures = ", ".join(f"{name} {pair:.1f} / {cached:.1f}" for name, (pair, cached) in self.timings_ms.items())
        when = "measured now" if self.how == "measured" else f"measured earlier, cached in {self.cache_file}"
        fastest = min(self.timings_ms, key=lambda name: sum(self.timings_ms[name]))
        basis = ("the fastest pair + goal-cached p50 here" if fastest == f"{self.backend} {self.precision}" else
                 f"the fixed rule, {fastest} being faster by less than {CLEAR_MARGIN:g}x on busy CPUs")
        return f"auto runs {runs_on}: {basis} ({figures} ms; {when}{self._provisional_note()})"

    def _provisional_note(self) -> str:
        if not self.provisional:
            return ""
        busy = (self.others_share or 0.0) > BUSY_SHARE
        load = (f"other processes took {self.others_share:.0%} of the CPUs" if busy else
                f"its runs uneven, p90 up to {self.spread:.1f}x p50")
        later = ("measured again at the next start" if self.measurements < MEASUREMENTS else
                 "rtd-edge bench --auto measures again")
        return f"; provisional, {load} ({self.measurements} of {MEASUREMENTS} measurements): {later}"


def cache_folder() -> Path:
    if os.environ.get("RTD_EDGE_CACHE"):
        return Path(os.environ["RTD_EDGE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rtd-edge"


def candidates() -> list[tuple[str, str]]:
    """(backend, precision) of every installed ONNX backend, in each precision it computes natively here."""
    from rtd_edge.model.files import ONNX

    found = []
    for backend in registry.BACKENDS.values():
        if backend.reads == ONNX and registry.installed(backend.name):
            native = backend.native_precisions()
            found += [(backend.name, p) for p in backend.precisions if p in native]
    return found


def cache_key(path: Path, threads: int | None) -> str:
    """What the measurement depends on: the CPU, the threads, the model's bytes, the backends' versions."""
    from importlib import metadata

    from rtd_edge.model.contract import goal_cache_paths
    from rtd_edge.model.files import ONNX
    from rtd_edge.runtime.cpu import cpu_features, cpu_model, physical_cores

    digest = hashlib.sha256()
    for file in (path, *goal_cache_paths(path)):
        if file.is_file():
            digest.update(_content_digest(file).encode())
    versions = {}
    for package in (b.library for b in registry.BACKENDS.values() if b.reads == ONNX):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    identity = {"cpu": cpu_model(), "features": cpu_features(), "cores": physical_cores(), "threads": threads,
                "model": digest.hexdigest(), "versions": versions, "format": FORMAT}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]


def _content_digest(file: Path) -> str:
    """What identifies a model file's content: the digest opening it checks (once a process, so its bytes are hashed
    once), else, where it carries none or no longer matches it, the sha256 of its bytes (opening it refuses it)."""
    from rtd_edge.errors import InputError
    from rtd_edge.files.inputs import sha256_of
    from rtd_edge.model.digest import verify_model

    try:
        return verify_model(file)
    except InputError:
        return sha256_of(file)


def read_cached(file: Path, allowed: list[tuple[str, str]]) -> AutoChoice | None:
    """The cached choice, or None where there is none, it does not parse, or it names no candidate now."""
    try:
        record = json.loads(file.read_text())
        choice = AutoChoice(**{k: record[k] for k in ("backend", "precision", "timings_ms", "provisional",
                                                      "measurements", "others_share", "spread")},
                            how="cached", cache_file=str(file))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    whole = record.get("format") == FORMAT and _are_timings(choice.timings_ms) and _is_load_record(choice)
    return choice if whole and (choice.backend, choice.precision) in allowed else None


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _are_timings(timings) -> bool:
    """Whether ``timings`` is what ``measure`` records: "backend precision" -> [pair ms, cached ms]."""
    return isinstance(timings, dict) and all(isinstance(pair, list) and len(pair) == 2 and all(map(_is_number, pair))
                                             for pair in timings.values())


def _is_load_record(choice: AutoChoice) -> bool:
    """Whether the cached choice's provisional fields are what ``auto_choice`` records."""
    return (isinstance(choice.provisional, bool) and isinstance(choice.measurements, int)
            and not isinstance(choice.measurements, bool) and choice.measurements >= 1 and _is_number(choice.spread)
            and (choice.others_share is None or _is_number(choice.others_share)))


def write_cached(file: Path, choice: AutoChoice) -> None:
    """Atomically (a temporary file in the same folder, then a rename). A cache that cannot be written is no
    failure, but every start then measures again, seconds each: a warning says so, and how to avoid it."""
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=file.parent, prefix=".auto-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"format": FORMAT, **{k: v for k, v in asdict(choice).items() if k not in ("how", "cache_file")}},
                      f, indent=1)
        os.replace(tmp, file)
    except OSError as err:
        try:
            os.unlink(tmp)
        except (OSError, UnboundLocalError):
            pass
        print(f"rtd-edge: warning: cannot keep the backend choice in {file.parent} ({err.strerror or err}), so "
              f"each start measures again; set RTD_EDGE_CACHE to a writable folder, or RTD_EDGE_AUTO=rule",
              file=sys.stderr, flush=True)


@contextlib.contextmanager
def one_measurement(file: Path) -> Iterator[None]:
    """While one process measures for ``file``, another starting with the same model waits and reads its
    choice: measuring side by side, each timed the other's load (2-3 times the quiet figures). The lock is
    flock(2) on a file beside the cache's, released by the kernel however its holder ends; where it cannot
    be made (a cache folder that cannot be written), each measures alone."""
    try:
        import fcntl

        file.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(file.with_suffix(".lock"), os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except (ImportError, OSError):
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"rtd-edge: waiting for another process's backend measurement ({file.name})", file=sys.stderr,
                  flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def measure(path: Path, threads: int | None, options: list[tuple[str, str]],
            announce: Callable[[float], None] = lambda seconds: None) -> Measurement:
    """Median ms of each candidate's pair and goal-cached path on a synthetic pair at the model's size, and how
    busy the CPUs were meanwhile. ``announce`` gets the seconds the timing will take, estimated from one call
    of each (an extra warm-up) once every candidate is open."""
    from rtd_edge.runtime.timing import others_share, read_cpu_times, time_interleaved

    detectors = {f"{b} {p}": registry.BACKENDS[b].open(path, threads, p) for b, p in options}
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
    start = time.perf_counter()
    for call in calls:
        call()
    announce((time.perf_counter() - start) * (WARMUP + RUNS + min(ROUNDS, RUNS)))
    before = read_cpu_times()
    stats = time_interleaved(calls, RUNS, WARMUP, rounds=ROUNDS)
    timings = {name: [pair.p50_ms, cached.p50_ms] for name, pair, cached in zip(detectors, stats[0::2], stats[1::2])}
    return Measurement(timings, others_share(before, read_cpu_times()), max(s.p90_ms / s.p50_ms for s in stats))


def fixed_rule(options: list[tuple[str, str]] | None = None) -> tuple[str, str]:
    """backends.choose's rule among ``options`` (default: every candidate): the backend of the lowest rank
    (OpenVINO where installed, else ONNX Runtime), in its fastest native precision."""

    def order(option: tuple[str, str]) -> tuple[int, int]:
        backend = registry.BACKENDS[option[0]]
        return backend.rank, backend.native_precisions().index(option[1])
    return min(options or candidates(), key=order)


def auto_choice(path: Path, threads: int | None, remeasure: bool = False) -> AutoChoice:
    """What ``--backend auto`` runs the ONNX model ``path`` on (see the module's docstring); ``remeasure``: measured
    now whatever the cache holds (``rtd-edge bench --auto``)."""

    installed = candidates()
    if not installed:
        from rtd_edge.errors import InputError

        raise InputError(f"{path}: no ONNX backend is installed (pip install rtd-edge)")
    # Not those that cannot run this graph (OpenVINO's bfloat16 an int8 graph alone); none left: the first
    # is chosen and says why when it opens.
    options = [option for option in installed if registry.BACKENDS[option[0]].cannot_run(path, option[1]) is None] or installed
    if os.environ.get("RTD_EDGE_AUTO") == "rule" or len(installed) == 1:
        return AutoChoice(*fixed_rule(options), how="rule" if len(installed) > 1 else "only")
    file = cache_folder() / f"{cache_key(path, threads)}.json"
    with one_measurement(file):
        return _measured_choice(path, threads, options, file, remeasure)


def _measured_choice(path: Path, threads: int | None, options: list[tuple[str, str]], file: Path,
                     remeasure: bool) -> AutoChoice:
    """The choice in ``file`` where it is settled, else measured (again) now and kept there."""
    cached = None if remeasure else read_cached(file, options)
    if cached is not None and not (cached.provisional and cached.measurements < MEASUREMENTS):
        return cached
    measurement = measure(path, threads, options, lambda seconds: announce(path, file, options, seconds, cached,
                                                                          remeasure))
    if cached is not None:   # a provisional choice measured again: the quieter measurement is kept
        earlier = Measurement(cached.timings_ms, cached.others_share, cached.spread)
        measurement = min((measurement, earlier), key=lambda m: (not m.quiet, m.others_share or 0.0, m.spread))
    backend, precision = measurement.pick(fixed_rule(options)).split(" ")
    choice = AutoChoice(backend, precision, "measured", measurement.timings_ms, str(file),
                        provisional=not measurement.quiet, measurements=cached.measurements + 1 if cached else 1,
                        others_share=measurement.others_share, spread=measurement.spread)
    write_cached(file, choice)
    return choice


def announce(path: Path, file: Path, options: list[tuple[str, str]], seconds: float, provisional: AutoChoice | None,
             remeasure: bool) -> None:
    """The line on stderr before a measurement: a first run is seconds longer than the next, and says why."""
    from rtd_edge.model.files import bundled_name

    name = bundled_name(path) or path.name
    when = ("again, as asked" if remeasure else
            f"again, the last measurement having run on busy CPUs ({provisional.measurements + 1} of {MEASUREMENTS})"
            if provisional else "once")
    print(f"rtd-edge: choosing a backend for {name} on this CPU, {when}: about {max(1, round(seconds))} s "
          f"(timing {', '.join(' '.join(o) for o in options)}; cached in {file.parent})", file=sys.stderr, flush=True)
