"""What OpenVINO's graphs taking the pixels saves (``_taking_pixels``), end to end, against numpy normalizing.

    python -m rtd_edge.benchmarks.openvino_pixels [--models small paper] [--threads 2] [--runs 200] [--repeats 2]

For each bundled model, two OpenVINO detectors in one process: the runtime's own (its graphs take uint8
pixels and normalize them), and a baseline whose graphs are compiled as exported, fed the numpy
normalization (``images.preprocess``, what ONNX Runtime and torch do) through the same decision and
regions. Their outputs are checked
equal first, then both are timed end to end on the reference pair, interleaved (runtime/timing.py) in 20
blocks, ``--repeats`` times. Compare the ratios, within one run.
"""

from __future__ import annotations

import argparse
from unittest import mock

import numpy as np

from rtd_edge.model import contract
from rtd_edge.runtime import open_detector
from rtd_edge.runtime.backends import openvino as openvino_backend
from rtd_edge.runtime.detector import decide
from rtd_edge.runtime.images import load_image, preprocess, resize_nearest
from rtd_edge.runtime.regions import find_regions
from rtd_edge.runtime.timing import time_interleaved


def as_exported(name: str, threads: int):
    """The model on OpenVINO with its graphs taking the contract's float input, as exported."""
    with mock.patch.object(openvino_backend, "_taking_pixels", lambda model, info: model):
        return open_detector(name, threads=threads, backend="openvino")


def numpy_normalized_detect(detector, goal: np.ndarray, current: np.ndarray):
    """The pipeline as it was before the graphs took the pixels: each image normalized in numpy."""
    goal_x, current_x = preprocess(goal, detector.info), preprocess(current, detector.info)
    probability, mask = decide(detector.logits(goal_x, current_x), detector.info.changed_class)
    mask = resize_nearest(mask.view(np.uint8), current.shape[:2]).view(bool)
    return probability, find_regions(mask, probability)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["small", "paper"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    goal, current = (load_image(p) for p in contract.reference_pair())
    calls, labels = [], []
    for name in args.models:
        ours, baseline = open_detector(name, threads=args.threads, backend="openvino"), as_exported(name, args.threads)
        result = ours.detect(goal, current)
        probability, regions = numpy_normalized_detect(baseline, goal, current)
        if not (np.array_equal(result.probability, probability) and result.regions == regions):
            raise SystemExit(f"{name}: the two pipelines disagree")
        calls += [lambda d=baseline: numpy_normalized_detect(d, goal, current), lambda d=ours: d.detect(goal, current)]
        labels.append(name)
    print("| model (OpenVINO) | numpy normalizes, p50 | its graphs take the pixels, p50 | ratio |")
    print("|---|---:|---:|---:|")
    for _ in range(args.repeats):
        stats = time_interleaved(calls, args.runs, warmup=5, rounds=20)
        for label, before, after in zip(labels, stats[::2], stats[1::2]):
            print(f"| {label} | {before.p50_ms:.2f} ms | {after.p50_ms:.2f} ms | {before.p50_ms / after.p50_ms:.3f}x |")


if __name__ == "__main__":
    main()
