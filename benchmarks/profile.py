"""Where an ONNX model's time goes: onnxruntime's profiler, summed per operator type.

    python -m rtd_edge.benchmarks.profile model.onnx [--threads 2] [--runs 10]

Prints a markdown table (ms per run and share of the total) for benchmarks/results.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import tempfile

from pathlib import Path

import numpy as np

from rtd_edge.runtime.backends.onnxruntime import open_session


def profile(model: str, threads: int = 2, runs: int = 10) -> dict[str, float]:
    """Milliseconds per run by operator type (kernel time only), in the session the runtime opens."""
    with tempfile.TemporaryDirectory() as scratch:
        session = open_session(Path(model), threads, profile_prefix=os.path.join(scratch, "ort"))
        feeds = {i.name: np.random.default_rng(0).random(i.shape).astype(np.float32) for i in session.get_inputs()}
        for _ in range(runs):
            session.run(None, feeds)
        with open(session.end_profiling()) as f:
            events = json.load(f)
    totals: dict[str, float] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            totals[e["args"]["op_name"]] += e["dur"] / 1000 / runs
    return dict(sorted(totals.items(), key=lambda kv: -kv[1]))


def markdown(per_op: dict[str, float], top: int = 15) -> str:
    total = sum(per_op.values())
    lines = ["| operator | ms per run | share |", "|---|---:|---:|"]
    lines += [f"| {op} | {ms:.2f} | {100 * ms / total:.1f} % |" for op, ms in list(per_op.items())[:top]]
    lines.append(f"| all ({len(per_op)} types) | {total:.2f} | 100 % |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    args = parser.parse_args()
    print(markdown(profile(args.model, args.threads, args.runs)))


if __name__ == "__main__":
    main()
