"""``rtd-edge average``: one checkpoint whose weights are the weighted mean of several (training/averaging.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rtd_edge.cli import checkpoint_argument


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("average", help="average the weights of checkpoints of one training lineage (a model soup)",
                       description="Write a checkpoint whose weights are the weighted mean of CKPTs' (a model soup; "
                                   "with a model and its fine-tuned self, WiSE-FT). The checkpoints must be of one "
                                   "network and descend from one run (fine-tuned from the same weights): such "
                                   "weights lie in one basin, and their mean is a network at least as good as the "
                                   "line between them. Choose the average's decision shift after, as for a run's "
                                   "best.pt (scripts/ship_model.sh).")
    p.add_argument("checkpoints", nargs="+", type=checkpoint_argument, metavar="CKPT",
                   help="checkpoints (a run's best.pt) or bundled models by name, two or more")
    p.add_argument("--weights", nargs="+", type=float, metavar="W",
                   help="each checkpoint's weight, in order (normalised to sum to 1) (default: equal)")
    p.add_argument("-o", "--out", type=Path, required=True, help="the averaged checkpoint (.pt)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.errors import require_torch

    require_torch("average")
    from rtd_edge.files.outputs import check_outputs
    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.training.averaging import average

    check_outputs([args.out], inputs=args.checkpoints)
    network, meta = average(args.checkpoints, args.weights)
    save_checkpoint(args.out, network, meta=meta)
    parts = ", ".join(f"{a['checkpoint']} x {a['share']:.3f}" for a in meta["averaged"])
    print(f"{args.out}: the mean of {parts}")
    return 0
