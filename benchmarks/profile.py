"""Where an ONNX model's time goes: the backend's own profiler, summed per operator type.

    python -m rtd_edge.benchmarks.profile model.onnx [--backend onnxruntime|openvino] [--threads 2] [--runs 10]
        [--nodes N]

Prints a markdown table (ms per run and share of the total) for benchmarks/results.md; ``--nodes N``
adds the N slowest nodes. OpenVINO's names are its fused operators (a "Subgraph" is a run of
element-wise ops, a "Reorder" a layout change between two of them) in float32.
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


def profile(model: str, threads: int = 2, runs: int = 10) -> tuple[dict[str, float], dict[str, float]]:
    """Milliseconds per run by operator type and by node (kernel time only), in the session the runtime opens."""
    with tempfile.TemporaryDirectory() as scratch:
        session = open_session(Path(model), threads, profile_prefix=os.path.join(scratch, "ort"))
        feeds = {i.name: np.random.default_rng(0).random(i.shape).astype(np.float32) for i in session.get_inputs()}
        for _ in range(runs):
            session.run(None, feeds)
        with open(session.end_profiling()) as f:
            events = json.load(f)
    totals: dict[str, float] = collections.Counter()
    nodes: dict[str, float] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            totals[e["args"]["op_name"]] += e["dur"] / 1000 / runs
            nodes[f'{e["name"].removesuffix("_kernel_time")} ({e["args"]["op_name"]})'] += e["dur"] / 1000 / runs
    return _slowest_first(totals), _slowest_first(nodes)


def profile_openvino(model: str, threads: int = 2, runs: int = 10) -> tuple[dict[str, float], dict[str, float]]:
    """The same from OpenVINO's per-node counters, the graph compiled as the runtime compiles it (float32)."""
    from rtd_edge.runtime.backends.openvino import shared_core
    from rtd_edge.model.shared_weights import complete_model

    core = shared_core()
    graph = core.read_model(complete_model(model).source)
    compiled = core.compile_model(graph, "CPU", {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY",
                                                 "INFERENCE_NUM_THREADS": threads, "PERF_COUNT": True})
    request = compiled.create_infer_request()
    feeds = {p.get_any_name(): np.random.default_rng(0).random(list(p.get_shape())).astype(np.float32)
             for p in graph.inputs}
    request.infer(feeds)   # the first run allocates
    totals: dict[str, float] = collections.Counter()
    nodes: dict[str, float] = collections.Counter()
    for _ in range(runs):
        request.infer(feeds)
        for node in request.profiling_info:
            ms = node.real_time.total_seconds() * 1e3 / runs
            totals[node.node_type] += ms
            nodes[f"{node.node_name} ({node.node_type})"] += ms
    return _slowest_first(totals), _slowest_first(nodes)


def _slowest_first(times: dict[str, float]) -> dict[str, float]:
    return dict(sorted(((k, v) for k, v in times.items() if v > 0), key=lambda kv: -kv[1]))


def markdown(per_op: dict[str, float], top: int = 15, what: str = "operator") -> str:
    total = sum(per_op.values())
    lines = [f"| {what} | ms per run | share |", "|---|---:|---:|"]
    lines += [f"| {op} | {ms:.2f} | {100 * ms / total:.1f} % |" for op, ms in list(per_op.items())[:top]]
    lines.append(f"| all ({len(per_op)} {what}s) | {total:.2f} | 100 % |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime")
    parser.add_argument("--nodes", type=int, default=0, help="also list this many of the slowest nodes")
    args = parser.parse_args()
    per_op, per_node = (profile_openvino if args.backend == "openvino" else profile)(args.model, args.threads, args.runs)
    print(markdown(per_op))
    if args.nodes:
        print()
        print(markdown(per_node, args.nodes, "node"))


if __name__ == "__main__":
    main()
