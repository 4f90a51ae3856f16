"""``rtd-edge info CKPT``: what a checkpoint holds and what its network costs."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a checkpoint: parameters, multiply-adds, config, unused keys")
    p.add_argument("checkpoint", help="authors' state_dict (.pth) or rtd-edge checkpoint (.pt)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.torch_support import require_torch

    require_torch("info")
    from rtd_edge.checkpoint import build_model, load_checkpoint
    from rtd_edge.complexity import count_macs, count_parameters

    ckpt = load_checkpoint(args.checkpoint)
    model = build_model(ckpt, args.checkpoint)
    macs = count_macs(model, model.cfg.input_size)
    report = {
        "checkpoint": str(args.checkpoint),
        "format": ckpt.format,
        "parameters": count_parameters(model),
        "input_size": list(model.cfg.input_size),
        "multiply_adds": macs,
        "config": model.cfg.to_dict(),
        "unused_keys": ckpt.unused_keys,
        "meta": ckpt.meta,
    }
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    h, w = model.cfg.input_size
    print(f"checkpoint      {args.checkpoint} ({ckpt.format} format)")
    print(f"parameters      {report['parameters']:,} ({report['parameters'] / 1e6:.2f} M)")
    by_op = ", ".join(f"{op} {n / 1e9:.2f} G" for op, n in macs.items() if op != "total")
    print(f"multiply-adds   {macs['total'] / 1e9:.2f} G per {h}x{w} pair ({by_op})")
    print("config          " + json.dumps(model.cfg.to_dict()))
    print(f"unused keys     {len(ckpt.unused_keys)}" + (": " + ", ".join(ckpt.unused_keys) if ckpt.unused_keys else ""))
    if ckpt.meta:
        print("meta            " + json.dumps(ckpt.meta, default=str))
    return 0
