"""Latency results: one configuration's figures, the machine they ran on, a table.

Figures are medians and percentiles of wall-clock time over repeated runs after warm-up
(``rtd_edge.runtime.timing``); on a shared machine compare configurations measured in the same
run, by their ratios.
"""

from __future__ import annotations

import os
import platform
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
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        pass
    return info


def table(results: list[Result]) -> str:
    """One row per configuration, columns sized from their contents. /eager: over the same model's PyTorch
    eager end-to-end p50; x paper: how many times faster than the paper model's auto pair row."""
    eager = {r.model: r.end_to_end.p50_ms for r in results if r.backend == "torch"}
    paper = next((r.end_to_end.p50_ms for r in results if r.model == "paper" and r.default and not r.goal_cached), None)
    cores = physical_cores()
    head = ("configuration", "backend", "prec", "thr", "e2e p50", "p90", "p99", "mean", "pairs/s", "infer p50",
            "/18ms", "/eager", "x paper")
    rows = []
    for r in results:
        e = r.end_to_end
        rows.append((f"{r.name} *" if r.default else r.name, r.backend, r.precision, str(r.threads or cores or "-"),
                     f"{e.p50_ms:.1f}", f"{e.p90_ms:.1f}", f"{e.p99_ms:.1f}", f"{e.mean_ms:.1f}", f"{e.pairs_per_s:.1f}",
                     f"{r.inference.p50_ms:.1f}", f"{e.p50_ms / PAPER_GPU_MS:.2f}",
                     f"{e.p50_ms / eager[r.model]:.2f}" if r.model in eager else "-",
                     f"{paper / e.p50_ms:.1f}" if paper else "-"))
    widths = [max(len(row[i]) for row in [head, *rows]) for i in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w) if i < 3 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    lines = [line(head), "-" * len(line(head)), *(line(row) for row in rows)]
    lines.append("times in ms; thr: threads; /18ms: end-to-end p50 over the paper's RTX 3090 figure; /eager: over "
                 "the same model's PyTorch eager end-to-end p50 in this run; x paper: the paper model's auto pair row "
                 "over this row" + ("; *: what --backend auto runs on this machine" if any(r.default for r in results)
                                    else ""))
    return "\n".join(lines)
