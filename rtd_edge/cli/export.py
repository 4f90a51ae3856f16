"""``rtd-edge export CKPT``: write a verified ONNX model."""

from __future__ import annotations

import argparse
from pathlib import Path

from rtd_edge.model.contract import DEFAULT_OPSET, MIN_OPSET
from rtd_edge.cli import checkpoint_argument


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to a verified ONNX model",
                       description="Export a checkpoint (the authors' .pth or an rtd-edge .pt) to ONNX with the "
                                   "model's input contract in its metadata, and verify the graph against PyTorch "
                                   "before keeping it. Optionally also the goal-caching graphs and an int8 model.")
    p.add_argument("checkpoint", type=checkpoint_argument,
                   help="authors' state_dict or rtd-edge checkpoint, or a bundled model's weights by name (small, paper)")
    p.add_argument("-o", "--out", help="ONNX file to write (default: CKPT with .onnx)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, {MIN_OPSET} or newer")
    p.add_argument("--size", type=int, metavar="N",
                   help="export at N x N pixels instead of the checkpoint's input size (a multiple of the "
                        "encoder's stride, 32 for the paper's model): smaller is faster, less accurate")
    p.add_argument("--no-fuse", dest="fuse", action="store_false",
                   help="export the network as trained, without the exact inference rewrites")
    p.add_argument("--goal-cache", action="store_true",
                   help="also write OUTPUT.goal.onnx (goal lane) and OUTPUT.detect.onnx (current lane and "
                        "fusion), so a known goal view is encoded once")
    p.add_argument("--int8", action="store_true",
                   help="also write an int8 model (OUTPUT with .int8.onnx), calibrated on --calib")
    p.add_argument("--bundle", action="store_true",
                   help="write the bundled model's layout instead: OUTPUT the int8 pair graph (for ONNX Runtime), "
                        "OUTPUT.goal.onnx and OUTPUT.detect.onnx the float goal-caching graphs stored as float16 "
                        "(goal caching on both backends, OpenVINO's pair path) and OUTPUT.weights.json, the map that "
                        "rebuilds the checkpoint from their weights; needs --calib")
    p.add_argument("--bundle-pair", choices=("int8", "float"), default="int8",
                   help="the bundle's pair graph: int8 (needs --calib), or float in float16 storage (the small "
                        "model's: no faster in int8 on CPUs without VNNI)")
    p.add_argument("--calib", type=Path, help="dataset folder whose pairs calibrate the int8 model")
    p.add_argument("--calib-samples", type=int, default=64, help="calibration pairs")
    p.set_defaults(func=run)


def default_output(checkpoint: Path, with_goal_cache: bool) -> Path:
    """Without -o: CKPT.onnx beside the checkpoint (a bundled model's: NAME.onnx here), never over a file."""
    from rtd_edge.model.contract import goal_cache_paths
    from rtd_edge.errors import InputError
    from rtd_edge.model.files import bundled_name

    name = bundled_name(checkpoint)
    output = Path(f"{name}.onnx") if name else checkpoint.with_suffix(".onnx")
    for path in [output, *(goal_cache_paths(output) if with_goal_cache else [])]:
        if path.exists():
            raise InputError(f"{path}: exists; pass -o {path} to replace it, or another -o")
    return output


def run(args: argparse.Namespace) -> int:
    from rtd_edge.errors import require_torch

    require_torch("export")
    from rtd_edge.cli import progress
    from rtd_edge.model.contract import goal_cache_paths
    from rtd_edge.errors import InputError
    from rtd_edge.export.onnx_export import export_onnx
    from rtd_edge.model.files import files_read_by
    from rtd_edge.files.outputs import OutputSet, check_outputs

    output = Path(args.out) if args.out else default_output(Path(args.checkpoint), args.bundle or args.goal_cache)
    int8_path = output.with_suffix(".int8.onnx")
    quantizing = args.int8 or (args.bundle and args.bundle_pair == "int8")
    if args.bundle and (args.int8 or args.goal_cache):
        raise InputError("--bundle writes the int8 graph and the goal-caching graphs itself; "
                         "leave out --int8 and --goal-cache")
    if quantizing and (args.calib is None or not args.calib.is_dir()):
        flag = "--bundle" if args.bundle else "--int8"
        raise InputError(f"{flag} needs --calib DATA_DIR, a dataset folder ({args.calib} is not one)")
    if args.calib_samples < 1:
        raise InputError(f"--calib-samples must be at least 1, got {args.calib_samples}")
    if quantizing:
        from rtd_edge.export.quantize import check_calibration_data

        check_calibration_data(args.calib)
    if args.bundle:
        return _run_bundle(args, output)
    written = [output, *(goal_cache_paths(output) if args.goal_cache else ()), *([int8_path] if args.int8 else ())]
    check_outputs(written, inputs=files_read_by(args.checkpoint), input_dirs=[args.calib] if args.int8 else [])
    graphs = f"{output} and its goal-caching graphs" if args.goal_cache else str(output)
    progress("export", f"exporting {args.checkpoint} to {graphs}, then verifying against PyTorch "
                       "(a minute or so on a CPU)")
    with OutputSet() as staged:   # the float model is written only with its int8 model, when asked for
        report = export_onnx(args.checkpoint, output, opset=args.opset, fuse=args.fuse, goal_cache=args.goal_cache,
                             size=args.size)
        q = _quantize(staged.staged(output), int8_path, args) if args.int8 else None
    print(report.table())
    height, width = report.input_size
    print(f"wrote {output} ({height}x{width}, verified against PyTorch on {len(report.checks)} pairs)")
    if report.goal_cache_diff is not None:
        print(f"wrote {output.with_suffix('.goal.onnx')} and {output.with_suffix('.detect.onnx')} "
              f"(goal-cached logits within {report.goal_cache_diff:.2e} of PyTorch on the fixture pair)")
    if q is not None:
        print(f"wrote {int8_path}: {q.quantized} layers int8, {len(q.kept_float)} kept float; mask agreement "
              f"with the float model {100 * q.agreement:.3f} % on held-out pairs (max |dp| {q.max_prob_diff:.3f})")
    return 0


def _run_bundle(args: argparse.Namespace, output: Path) -> int:
    from rtd_edge.model.files import files_read_by, weight_map_path
    from rtd_edge.cli import progress
    from rtd_edge.model.contract import goal_cache_paths
    from rtd_edge.export.bundle import export_bundle
    from rtd_edge.files.outputs import check_outputs

    goal_path, detect_path = goal_cache_paths(output)
    weight_map = weight_map_path(output)
    check_outputs([output, goal_path, detect_path, weight_map], inputs=files_read_by(args.checkpoint),
                  input_dirs=[args.calib] if args.calib else [])
    pair = (f"the pair graph calibrated to int8 on {args.calib}" if args.bundle_pair == "int8"
            else "the pair graph stored as float16")
    progress("export", f"exporting {args.checkpoint} as a bundle at {output}: float graphs verified against "
                       f"PyTorch, {pair}, the goal-caching graphs stored as float16 (minutes on a CPU)")
    report, q, diff = export_bundle(Path(args.checkpoint), output, args.calib, args.calib_samples,
                                    opset=args.opset, size=args.size, fuse=args.fuse, pair=args.bundle_pair,
                                    log=lambda message: progress("export", message))
    print(report.table())
    height, width = report.input_size
    if q is None:
        print(f"wrote {output}: float pair graph ({height}x{width}) in float16 storage")
    else:
        print(f"wrote {output}: int8 pair graph ({height}x{width}), {q.quantized} layers int8, {len(q.kept_float)} "
              f"kept float; mask agreement with the float model {100 * q.agreement:.3f} % on held-out pairs "
              f"(max |dp| {q.max_prob_diff:.3f})")
    print(f"wrote {goal_path} and {detect_path}: float graphs in float16 storage, logits within {diff:.2e} of "
          "the float32 export (itself verified against PyTorch)")
    print(f"wrote {weight_map}: the checkpoint, rebuilt from those graphs' weights bit for bit")
    return 0


def _quantize(float_model: Path, int8_path: Path, args: argparse.Namespace):
    """The int8 model of ``float_model`` (not yet in its place) into ``int8_path``."""
    from rtd_edge.cli import progress
    from rtd_edge.export.quantize import quantize_int8
    from rtd_edge.runtime import read_model_file

    progress("export", f"calibrating {int8_path} on {args.calib}, then checking it on held-out pairs")
    return quantize_int8(float_model, int8_path, args.calib, read_model_file(float_model),
                         args.calib_samples)
