"""The goal-cached path in int8 for CPUs with VNNI: the detect graph (current lane and fusion, what runs per
frame once the goal is encoded) quantized as the pair graph is, against its float graph on OpenVINO, side by
side in one process (runtime/timing.time_interleaved).

    rtd-edge export paper -o out/paper.onnx --goal-cache          # float32 paper.goal.onnx, paper.detect.onnx
    python -m rtd_edge.benchmarks.int8_goal_cache out/paper.onnx --data DATA --runs 50

Calibrates on goal-lane maps of DATA's train pairs, checks the int8 mask against float32 on its valid pairs,
and prints the CPU and the detect graph's p50 / p90 (ms, 2 threads) per precision; results.md has them.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main() -> None:
    import numpy as np
    import onnx
    import onnxruntime as ort
    import openvino as ov

    from rtd_edge.export.quantize import quantisable_nodes, quantize_graph
    from rtd_edge.data.layout import load_sample, sample_names
    from rtd_edge.model.files import read_model_file
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.runtime.detector import decide
    from rtd_edge.runtime.images import preprocess
    from rtd_edge.runtime.timing import time_interleaved

    parser = argparse.ArgumentParser()
    parser.add_argument("model", type=Path, help="a float pair graph exported with --goal-cache (its siblings beside)")
    parser.add_argument("--data", type=Path, required=True, help="a dataset: train calibrates, valid checks")
    parser.add_argument("--calib-samples", type=int, default=32)
    parser.add_argument("--check-samples", type=int, default=40)
    parser.add_argument("--runs", type=int, default=50)
    args = parser.parse_args()
    info = read_model_file(args.model)
    goal_graph, detect_graph = (args.model.with_suffix(suffix) for suffix in (".goal.onnx", ".detect.onnx"))
    goal_lane = ort.InferenceSession(str(goal_graph), providers=["CPUExecutionProvider"])
    maps = [o.name for o in goal_lane.get_outputs()]

    def feeds(split: str, count: int) -> list[dict]:
        found = []
        for name in sample_names(args.data / split)[:count]:
            goal, current, _ = load_sample(args.data / split, name)
            goal_maps = goal_lane.run(None, {info.inputs[0]: preprocess(goal, info)})
            found.append({**dict(zip(maps, goal_maps)), info.inputs[1]: preprocess(current, info)})
        return found

    core = ov.Core()
    with tempfile.TemporaryDirectory(prefix="rtd-int8-detect-") as scratch:
        int8_graph = Path(scratch) / "detect.int8.onnx"
        nodes = quantisable_nodes(onnx.load(str(detect_graph), load_external_data=False))
        quantize_graph(detect_graph, int8_graph, feeds("train", args.calib_samples), nodes)
        rows = {"float32": (detect_graph, "f32"), "bfloat16": (detect_graph, "bf16"), "int8": (int8_graph, "f32"),
                "int8, bfloat16 for the rest": (int8_graph, "bf16")}
        compiled = {name: core.compile_model(core.read_model(str(path)), "CPU", {
            "INFERENCE_NUM_THREADS": 2, "INFERENCE_PRECISION_HINT": hint, "PERFORMANCE_HINT": "LATENCY"})
            for name, (path, hint) in rows.items()}
    check = feeds("valid", args.check_samples)

    def changed(model, feed) -> np.ndarray:
        return decide(model(feed)[0], info.changed_class)[1]

    reference = [changed(compiled["float32"], feed) for feed in check]
    agreement = {name: np.mean([(changed(model, feed) == ref).mean() for feed, ref in zip(check, reference)])
                 for name, model in compiled.items()}
    stats = time_interleaved([lambda m=model: m(check[0]) for model in compiled.values()], runs=args.runs)
    print(f"CPU: {cpu_model()}; {' '.join(cpu_features())}; 2 threads; {detect_graph.name}, {len(nodes)} layers "
          f"quantizable; side by side, ms")
    print("| detect graph on OpenVINO | p50 | p90 | mask agreement with float32 |\n|---|---:|---:|---:|")
    for (name, share), s in zip(agreement.items(), stats):
        print(f"| {name} | {s.p50_ms:.1f} | {s.p90_ms:.1f} | {100 * share:.2f} % |")


if __name__ == "__main__":
    main()
