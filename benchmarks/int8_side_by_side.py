"""int8 against float on each backend, side by side in one process (runtime/timing.time_interleaved), for
CPUs with VNNI: does an int8 graph beat the bundled float graphs there?

    rtd-edge export small -o out/small.onnx --int8 --calib DATA     # out/small.int8.onnx
    rtd-edge export paper -o out/paper.onnx --int8 --calib DATA
    python -m rtd_edge.benchmarks.int8_side_by_side out/small.int8.onnx out/paper.int8.onnx --runs 40

Prints the CPU and the pair inference p50 / p90 (ms, 2 threads) of each configuration; results.md has them.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    from rtd_edge.model.contract import reference_pair
    from rtd_edge.runtime import open_detector
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.runtime.timing import time_interleaved

    parser = argparse.ArgumentParser()
    parser.add_argument("small_int8", type=Path)
    parser.add_argument("paper_int8", type=Path)
    parser.add_argument("--runs", type=int, default=40)
    args = parser.parse_args()
    rows = [("small", "openvino", "bfloat16"), ("small", "openvino", "float32"), (args.small_int8, "openvino", "auto"),
            ("small", "onnxruntime", "float32"), (args.small_int8, "onnxruntime", "auto"),
            ("paper", "openvino", "bfloat16"), (args.paper_int8, "openvino", "auto"),
            ("paper", "onnxruntime", "auto")]
    goal, current = (str(p) for p in reference_pair())
    calls, names = [], []
    for model, backend, precision in rows:
        detector = open_detector(model, 2, backend, precision)
        goal_x, current_x = detector.prepare(goal), detector.prepare(current)
        calls.append(lambda d=detector, g=goal_x, c=current_x: d.logits(g, c))
        names.append(f"{Path(model).name} {detector.runs_on}")
    stats = time_interleaved(calls, runs=args.runs, warmup=3)
    print(f"CPU: {cpu_model()}; {' '.join(cpu_features())}; 2 threads; pair inference, side by side, ms")
    print("| model, backend, precision | p50 | p90 |\n|---|---|---|")
    for name, s in zip(names, stats):
        print(f"| {name} | {s.p50_ms:.1f} | {s.p90_ms:.1f} |")


if __name__ == "__main__":
    main()
