"""``rtd-edge info MODEL``: what a checkpoint or an ONNX model holds."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtd_edge.cli import MODEL_HELP, model_argument

# What a model file is called: JSON is never written under such a name (info --json MODEL, the MODEL misplaced).
MODEL_SUFFIXES = (".onnx", ".pt", ".pth")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a checkpoint or an ONNX model",
                       description="Describe a model file, told apart by its bytes. A checkpoint: parameters, "
                                   "multiply-adds (counted on the network), config and the keys its forward pass "
                                   "does not use (needs torch). An ONNX model: its input contract, precision, "
                                   "opset, inputs and outputs, the checkpoint it came from and its goal-caching "
                                   "graphs (torch-free).")
    p.add_argument("model", metavar="MODEL", type=model_argument, nargs="?",
                   help=f"{MODEL_HELP} (rtd-edge's), an authors' state_dict (.pth) or an rtd-edge checkpoint (.pt) "
                        "(default: each bundled model)")
    p.add_argument("--json", metavar="FILE", help="write the description as JSON to FILE (- prints it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.errors import InputError
    from rtd_edge.model.files import ONNX, files_read_by, require_model
    from rtd_edge.files.outputs import check_outputs, write_text_atomic

    to_file = args.json not in (None, "-")
    if args.model is None and to_file and Path(args.json).suffix in MODEL_SUFFIXES:
        raise InputError(f"--json {args.json}: names a model file as the JSON to write; give the MODEL first "
                         f"(rtd-edge info MODEL --json FILE, or --json - to print)")
    if to_file:
        check_outputs([args.json], inputs=files_read_by(args.model))
    if args.model is None:
        return describe_bundled(args.json)
    describe = describe_onnx if require_model(args.model) == ONNX else describe_checkpoint
    report, lines = describe(args.model)
    if args.json is None:
        print("\n".join(lines))
    elif to_file:
        write_text_atomic(args.json, json.dumps(report, indent=2, default=str) + "\n")
        print(f"{args.model}: described in {args.json}")
    else:
        print(json.dumps(report, indent=2, default=str))
    return 0


def describe_bundled(json_flag: str | None) -> int:
    """Every bundled model, as ``info NAME`` describes each (the default first)."""
    from rtd_edge.errors import InputError
    from rtd_edge.model.files import DEFAULT_MODEL_NAME, bundled_models
    from rtd_edge.files.outputs import write_text_atomic

    models = bundled_models()
    if not models:
        raise InputError("no model is bundled in this install; give a MODEL to describe")
    reports, blocks = {}, []
    for name, path in models.items():
        reports[name], lines = describe_onnx(path)
        default = " (the default)" if name == DEFAULT_MODEL_NAME else ""
        blocks.append("\n".join([f"bundled model   {name}{default}", *lines]))
    if json_flag is None:
        print("\n\n".join(blocks))
    elif json_flag == "-":
        print(json.dumps(reports, indent=2, default=str))
    else:
        write_text_atomic(json_flag, json.dumps(reports, indent=2, default=str) + "\n")
        print(f"the bundled models: described in {json_flag}")
    return 0


def describe_checkpoint(path: Path) -> tuple[dict, list[str]]:
    from rtd_edge.errors import require_torch

    require_torch("info")
    from rtd_edge.network.checkpoint import network_of, load_checkpoint
    from rtd_edge.network.complexity import count_macs, count_parameters

    ckpt = load_checkpoint(path)
    model = network_of(ckpt, str(path))
    macs = count_macs(model, model.cfg.input_size)
    report = {
        "checkpoint": str(path),
        "format": ckpt.format,
        "parameters": count_parameters(model),
        "input_size": list(model.cfg.input_size),
        "multiply_adds": macs,
        "config": model.cfg.to_dict(),
        "unused_keys": ckpt.unused_keys,
        "meta": ckpt.meta,
    }
    h, w = model.cfg.input_size
    by_op = ", ".join(f"{op} {n / 1e9:.2f} G" for op, n in macs.items() if op != "total")
    lines = [
        f"checkpoint      {path} ({ckpt.format} format)",
        f"parameters      {report['parameters']:,} ({report['parameters'] / 1e6:.2f} M)",
        f"multiply-adds   {macs['total'] / 1e9:.2f} G per {h}x{w} pair ({by_op})",
        "config          " + json.dumps(model.cfg.to_dict()),
        f"unused keys     {len(ckpt.unused_keys)}" + (": " + ", ".join(ckpt.unused_keys) if ckpt.unused_keys else ""),
    ]
    if ckpt.meta:
        lines.append("meta            " + json.dumps(ckpt.meta, default=str))
    return report, lines


def describe_onnx(path: Path) -> tuple[dict, list[str]]:
    from rtd_edge.model import contract
    from rtd_edge.model.protobuf import read_onnx
    from rtd_edge.runtime import read_model_info
    from rtd_edge.runtime.backends import auto_choice, open_detector

    # Opening it as --backend auto does checks its content digest, its contract and its goal-caching
    # graphs' source; the file's own contract (its precision, not the backend's) is then read once.
    choice = auto_choice(path, None)
    detector = open_detector(path, None, choice.backend, choice.precision)
    model = read_onnx(path)
    metadata, inputs, outputs = model.interface
    info = read_model_info(str(path), metadata, inputs, outputs)
    siblings = [p for p in contract.goal_cache_paths(path) if p.is_file()]
    report = {
        "model": str(path),
        "size_bytes": path.stat().st_size,
        "precision": info.precision,
        "opsets": model.opsets,
        "inputs": {arg.name: list(arg.shape) for arg in inputs},
        "outputs": {arg.name: list(arg.shape) for arg in outputs},
        "input_size": list(info.input_size),
        "color_order": info.color_order,
        "normalization": {"scale": info.scale, "offset": info.offset},
        "changed_class": info.changed_class,
        "source_sha256": metadata.get(contract.PREFIX + "source_sha256"),
        "config": metadata.get(contract.PREFIX + "config"),
        "goal_cache": [str(p) for p in siblings] if detector.caches_goals else [],
        "auto_backend": detector.runs_on,
    }
    h, w = info.input_size
    opsets = ", ".join(f"{domain or 'ai.onnx'} {version}" for domain, version in report["opsets"].items())
    lines = [
        f"ONNX model      {path} ({report['size_bytes'] / 1e6:.1f} MB, {info.precision}, opset {opsets})",
        "inputs          " + ", ".join(f"{name} {shape}" for name, shape in report["inputs"].items()),
        "outputs         " + ", ".join(f"{name} {shape}" for name, shape in report["outputs"].items()),
        f"contract        {h}x{w} {info.color_order}, x * {info.scale:g} {'-' if info.offset < 0 else '+'} "
        f"{abs(info.offset):g}, "
        f"class {info.changed_class} = changed",
        f"source          sha256 {report['source_sha256'] or 'not recorded'}",
        "goal cache      " + _goal_cache_line(report["goal_cache"], siblings),
        f"runs on         {report['auto_backend']} (--backend auto on this machine)",
    ]
    if report["config"]:
        lines.append("config          " + report["config"])
    return report, lines


def _goal_cache_line(used: list[str], present: list[Path]) -> str:
    if used:
        return ", ".join(used)
    if present:
        return f"incomplete: only {present[0]} (export again with --goal-cache)"
    return "none (export with --goal-cache to encode a goal once)"
