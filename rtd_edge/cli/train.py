"""``rtd-edge train``: train a variant of the network on a dataset folder."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.config import VARIANTS

    p = sub.add_parser("train", help="train the network (the reference recipe, resumable)")
    p.add_argument("--data", required=True, help="dataset folder with train/ and valid/ splits")
    p.add_argument("--out", required=True, help="run folder: state.pt, best.pt, log.jsonl, curves.png")
    p.add_argument("--variant", choices=list(VARIANTS), default="paper", help="the paper's Table 2 variants")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--batch-size", type=int, default=16, help="global batch (split over torchrun processes)")
    p.add_argument("--val-batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the authors' code's 1e-4); with "
                                            "--resume, the new base rate from the next epoch on")
    p.add_argument("--patience", type=int, default=5, help="stop after this many epochs without a better val loss")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-train-samples", type=int, help="use only the first N training samples")
    p.add_argument("--max-val-samples", type=int, help="use only the first N validation samples")
    p.add_argument("--workers", type=int, default=1, help="data-loading processes")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True,
                   help="bfloat16 autocast (default on; about 2x faster on CPUs with AMX/AVX-512)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last epoch")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.torch_support import require_torch

    require_torch("train")
    from rtd_edge.errors import InputError
    from rtd_edge.training import TrainSettings, train

    for name in ("epochs", "batch_size", "val_batch_size", "patience", "max_train_samples", "max_val_samples"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    if args.lr is not None and args.lr <= 0:
        raise InputError(f"--lr must be positive, got {args.lr}")
    chosen_lr = {} if args.lr is None else {"lr": args.lr}   # else TrainSettings' default, the authors' 1e-4
    settings = TrainSettings(
        data=args.data, out=args.out, variant=args.variant, epochs=args.epochs, batch_size=args.batch_size,
        val_batch_size=args.val_batch_size, patience=args.patience, seed=args.seed,
        max_train_samples=args.max_train_samples, max_val_samples=args.max_val_samples,
        bf16=args.bf16, workers=args.workers, **chosen_lr,
    )
    summary = train(settings, resume=args.resume, new_lr=args.lr if args.resume else None)
    if summary["main"]:
        print(f"stopped ({summary['stopped']}) after {len(summary['history'])} epochs; best epoch "
              f"{summary['best_epoch']} (val loss {summary['best_val_loss']:.4f}); best.pt in {args.out}")
    return 0
