"""Input size as an edge knob: accuracy and latency of one checkpoint exported at several sizes.

    python -m rtd_edge.benchmarks.sizes CKPT DATA --work DIR [--sizes 128 160 192 224 256]
        [--layout bundle|float] [--measure accuracy latency] [--threads 2] [--runs 20] [--json FILE]

Each size is exported in the bundle layout (``rtd-edge export CKPT --bundle --size N``; or, with
``--layout float``, as float graphs with ``--goal-cache``) into DIR/LAYOUT/N/, kept there and reused
by later runs of the same checkpoint. Accuracy is the test split's
mIoU and F1 with the masks at the dataset's full 256x256 (a smaller model's mask is resized up, as
the runtime returns it), on the backend ``--backend auto`` picks; it needs no quiet machine.
Latency times every size's configurations (each backend, with and without the goal cached)
interleaved in one run, like ``rtd-edge bench``; run it on a quiet machine and compare ratios.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rtd_edge.cli import checkpoint_argument
from rtd_edge.errors import InputError

SIZES = (128, 160, 192, 224, 256)


LAYOUTS = ("bundle", "float")   # the bundle (int8 pair graph + float goal cache), or float graphs only


def export_at(checkpoint: Path, data: Path, work: Path, size: int, layout: str, log) -> Path:
    """DIR/LAYOUT/N/model.onnx (with its goal-caching graphs), exported unless this checkpoint's is there.

    ``float`` (``export --goal-cache``) skips the int8 calibration, most of a bundle's export time:
    it times ONNX Runtime in float32, not int8; OpenVINO and the accuracy on it are the same.
    """
    from rtd_edge.model import contract
    from rtd_edge.files.inputs import sha256_of
    from rtd_edge.export.bundle import export_bundle
    from rtd_edge.export.onnx_export import export_onnx
    from rtd_edge.model.protobuf import read_onnx

    path = work / layout / str(size) / "model.onnx"
    if all(p.is_file() for p in (path, *contract.goal_cache_paths(path))):
        metadata = read_onnx(path).metadata
        if metadata.get(contract.PREFIX + "source_sha256") == sha256_of(checkpoint):
            return path
    path.parent.mkdir(parents=True, exist_ok=True)
    log(f"exporting {checkpoint} at {size}x{size} into {path.parent} ({layout})")
    if layout == "bundle":
        export_bundle(checkpoint, path, data, 64, opset=contract.DEFAULT_OPSET, size=size, log=lambda message: None)
    else:
        export_onnx(checkpoint, path, goal_cache=True, size=size)
    return path


def measure_accuracy(models: dict[int, Path], data: Path, threads: int | None, log) -> dict[int, dict]:
    from rtd_edge.runtime import open_detector
    from rtd_edge.evaluation.report import evaluate

    rows = {}
    for size, path in models.items():
        detector = open_detector(path, threads)
        log(f"evaluating {size}x{size} on {data / 'test'} ({detector.runs_on})")
        ev = evaluate(detector, data, "test")
        rows[size] = {"miou": ev.model["miou"], "f1": ev.model["f1"], "ran_on": detector.runs_on}
    return rows


def measure_latency(models: dict[int, Path], threads: int | None, runs: int, log) -> list:
    """Every size's configurations, timed in turns on the fixture pair (see rtd_edge.runtime.bench.latency)."""
    from rtd_edge.model import contract
    from rtd_edge.runtime.bench.configurations import model_configurations
    from rtd_edge.runtime.bench.latency import Result
    from rtd_edge.runtime.timing import time_interleaved
    from rtd_edge.runtime.images import load_image

    goal_path, current_path = contract.reference_pair()
    goal, current = load_image(goal_path, "goal image"), load_image(current_path, "current image")
    configs = []
    for size, path in models.items():
        configs += model_configurations(path, threads, f"{size} ", log)
    calls = []
    for config in configs:
        goal_in = config.detector.encode_goal(goal) if config.goal_cached else goal
        calls.append(lambda d=config.detector, g=goal_in: d.detect(g, current))
    log(f"timing {len(configs)} configurations, {runs} runs each, in turns")
    stats = time_interleaved(calls, runs)
    return [Result(c.name, c.backend, c.precision, threads, s, s, c.input_size, c.goal_cached)
            for c, s in zip(configs, stats)]


def table(sizes: list[int], accuracy: dict[int, dict], latency: list) -> str:
    """Rows: sizes; columns: accuracy, then each configuration's end-to-end p50."""
    kinds = []
    for r in latency:
        kind = r.name.split(" ", 1)[1]
        if kind not in kinds:
            kinds.append(kind)
    head = ["size", "test mIoU", "test F1", *[f"{k} (ms)" for k in kinds]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    for size in sizes:
        acc = accuracy.get(size)
        cells = [f"{size}x{size}", f"{acc['miou']:.1f}" if acc else "", f"{acc['f1']:.1f}" if acc else ""]
        by_kind = {r.name.split(" ", 1)[1]: r.end_to_end.p50_ms for r in latency if r.input_size[0] == size}
        cells += [f"{by_kind[k]:.1f}" if k in by_kind else "" for k in kinds]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtd_edge.benchmarks.sizes", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=checkpoint_argument,
                   help="the weights to export at each size: a checkpoint, or a bundled model by name")
    p.add_argument("data", type=Path, help="dataset folder: int8 calibration, and the test split for accuracy")
    p.add_argument("--work", type=Path, required=True, help="folder for the exports (kept and reused)")
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="square input sizes (multiples of 32)")
    p.add_argument("--layout", choices=LAYOUTS, default="bundle", help="what each size is exported as")
    p.add_argument("--measure", nargs="+", choices=("accuracy", "latency"), default=["accuracy", "latency"])
    p.add_argument("--threads", type=int, default=2, help="CPU threads for one inference")
    p.add_argument("--runs", type=int, default=20, help="timed runs per configuration")
    p.add_argument("--json", type=Path, help="write the results as JSON")
    args = p.parse_args(argv)

    def log(message: str) -> None:
        print(f"sizes: {message}", file=sys.stderr)

    from rtd_edge.errors import RTDError
    from rtd_edge.files.outputs import write_text_atomic

    try:
        if not (args.data / "test").is_dir():
            raise InputError(f"{args.data}: no test split")
        models = {size: export_at(args.checkpoint, args.data, args.work, size, args.layout, log) for size in args.sizes}
        accuracy = measure_accuracy(models, args.data, args.threads, log) if "accuracy" in args.measure else {}
        latency = measure_latency(models, args.threads, args.runs, log) if "latency" in args.measure else []
    except RTDError as err:   # one line, as the CLI's commands say it
        print(f"sizes: error: {err}", file=sys.stderr)
        return err.exit_code
    print(table(args.sizes, accuracy, latency))
    if args.json:
        payload = {"checkpoint": str(args.checkpoint), "accuracy": accuracy, "latency": [r.to_dict() for r in latency]}
        write_text_atomic(args.json, json.dumps(payload, indent=2) + "\n")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
