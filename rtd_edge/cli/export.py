"""``rtd-edge export CKPT``: write a verified ONNX model."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to a verified ONNX model")
    p.add_argument("checkpoint", help="authors' state_dict or rtd-edge checkpoint")
    p.add_argument("-o", "--output", help="ONNX file to write (default: CKPT with .onnx)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset, 18 or newer (default 18)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.torch_support import require_torch

    require_torch("export")
    from rtd_edge.export.onnx_export import export_onnx

    output = Path(args.output) if args.output else Path(args.checkpoint).with_suffix(".onnx")
    report = export_onnx(args.checkpoint, output, opset=args.opset)
    print(report.table())
    print(f"wrote {output} (verified against PyTorch on {len(report.checks)} pairs)")
    return 0
