"""Latency results: one configuration's figures, the machine they ran on, a table.

Figures are medians and percentiles of wall-clock time over repeated runs after warm-up
(``rtd_edge.runtime.timing``); on a shared machine compare configurations measured in the same
run, by their ratios.
"""

from __future__ import annotations

import os
from importlib import metadata
import platform
import textwrap
from dataclasses import asdict, dataclass

from rtd_edge.runtime.cpu import cpu_features, cpu_model, physical_cores
from rtd_edge.runtime.timing import Stats

PAPER_GPU_MS = 18.0   # the paper's figure on an RTX 3090


@dataclass
class Result:
    """One configuration: end-to-end figures at the top level, inference alone nested."""

    name: str
    backend: str
    precision: str
    threads: int | None         # None: the backend's default, one per physical core
    end_to_end: Stats
    inference: Stats
    input_size: tuple[int, int] = (256, 256)   # [height, width] the graph runs at
    goal_cached: bool = False   # the goal encoded once beforehand: only the current lane and fusion timed
    default: bool = False       # what --backend auto runs on this machine
    model: str = ""             # the bundled model's name (small, paper), or the model file's name

    def to_dict(self) -> dict:
        return {"name": self.name, "model": self.model, "backend": self.backend, "precision": self.precision,
                "threads": self.threads, "input_size": list(self.input_size), "goal_cached": self.goal_cached,
                "default": self.default, **asdict(self.end_to_end), "inference": asdict(self.inference)}


def machine() -> dict:
    import onnxruntime

    info = {"cpu": cpu_model(), "features": cpu_features(), "physical_cores": physical_cores(),
            "logical_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(), "onnxruntime": onnxruntime.__version__}
    try:   # its version as installed: importing torch for it would cost seconds and a torch-free process
        info["torch"] = metadata.version("torch")
    except metadata.PackageNotFoundError:
        pass
    return info


def table(results: list[Result]) -> str:
    """One row per configuration (its name says model, backend and precision), columns sized from their contents
    (within 110 characters for the bundled models' names), then what the columns mean, the threads, and where
    a model's pair and goal-cached rows on one backend compute in different precisions, why.

    Speed-ups are end-to-end p50s: the paper model's auto pair row (vs paper), the same model's PyTorch eager
    (vs eager) and the paper's RTX 3090 figure (vs GPU) over this row's."""
    eager = {r.model: r.end_to_end.p50_ms for r in results if r.backend == "torch"}
    paper = next((r.end_to_end.p50_ms for r in results if r.model == "paper" and r.default and not r.goal_cached), None)
    head = ("configuration", "e2e p50", "p90", "infer p50", "speed-up vs paper", "vs eager", "vs GPU")
    rows = []
    for r in results:
        e = r.end_to_end
        rows.append((f"{r.name} *" if r.default else r.name, f"{e.p50_ms:.1f}", f"{e.p90_ms:.1f}",
                     f"{r.inference.p50_ms:.1f}", f"{paper / e.p50_ms:.2f}" if paper else "-",
                     f"{eager[r.model] / e.p50_ms:.2f}" if r.model in eager else "-", f"{PAPER_GPU_MS / e.p50_ms:.2f}"))
    widths = [max(len(row[i]) for row in [head, *rows]) for i in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    threads = {r.threads for r in results}
    cores = physical_cores()
    counts = sorted(t for t in threads if t)
    said = (f"{', '.join(map(str, counts))} thread{'s' if counts != [1] else ''}" if counts else
            f"one thread per physical core ({cores or '?'})")
    notes = [f"times in ms on {said}: end to end (read, preprocess, infer, decide, regions) and inference alone "
             f"(infer p50)",
             "speed-up: times faster end to end than the paper model's * pair row (vs paper), than the same model's "
             f"PyTorch eager in this run (vs eager), than the paper's RTX 3090 ({PAPER_GPU_MS:g} ms; vs GPU)"]
    if any(r.default for r in results):
        notes.append("*: what --backend auto runs on this machine")
    for model, backend, pair, cached in _precision_pairs(results):
        notes.append(f"{model} {backend}: its pair graph computes in {pair}, its goal-caching graphs in {cached} "
                     f"(the paper model's bundle ships its pair graph quantized for ONNX Runtime, the goal-caching "
                     f"graphs float)")
    lines = [line(head), "-" * len(line(head)), *(line(row) for row in rows)]
    return "\n".join(lines + [wrapped for note in notes for wrapped in textwrap.wrap(note, 110)])


def _precision_pairs(results: list[Result]) -> list[tuple[str, str, str, str]]:
    """(model, backend, pair precision, goal-cached precision) where the two differ; a goal-cached row is the
    one configuration's second row, after its pair row (a backend has one configuration per precision)."""
    found, pair = [], None
    for r in results:
        if not r.goal_cached:
            pair = r
        elif pair is not None and (pair.model, pair.backend) == (r.model, r.backend) and pair.precision != r.precision:
            found.append((r.model, r.backend, pair.precision, r.precision))
    return found
