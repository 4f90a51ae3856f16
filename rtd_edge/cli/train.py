"""``rtd-edge train``: train a variant of the network on a dataset folder with a recipe."""

from __future__ import annotations

import argparse
import math

from rtd_edge.cli import checkpoint_argument


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.model.config import VARIANTS
    from rtd_edge.training.recipes import AUGMENTS, CHANGED_PRIOR, DICE_SCOPES, HEAD_INITS, RECIPES

    p = sub.add_parser("train", help="train the network (a recipe; resumable to the step)",
                       description="Train on a dataset folder. --recipe paper is the authors' released code; "
                                   "--recipe cpu the small-budget recipe (rtd_edge/training/recipes.py). Options left "
                                   "out take the recipe's value.")
    p.add_argument("--data", required=True, action="append",
                   help="dataset folder with train/ and valid/ splits; repeat it to train on a mix (e.g. the "
                        "paper and robot profiles: their train splits joined, validation over every valid split)")
    p.add_argument("-o", "--out", required=True, help="run folder: state.pt, best.pt, log.jsonl, curves.png")
    # The options that say what a run is default to None, their defaults written in the help (those of
    # TrainSettings), so that --resume can tell an option given from one left out (see run).
    p.add_argument("--variant", choices=list(VARIANTS),
                   help="the network: the paper's, its Table 2 ablations, or small (the edge network) "
                        "(default: paper)")
    p.add_argument("--recipe", choices=list(RECIPES),
                   help="learning rate, schedule, dropout, size and selection (rtd_edge/training/recipes.py) (default: paper)")
    p.add_argument("--epochs", type=int, default=100, help="epochs in all (the cosine schedule spans them)")
    p.add_argument("--batch-size", type=int, help="global batch (split over torchrun processes) (default: 16)")
    p.add_argument("--val-batch-size", type=int, default=16, help="validation batch")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the recipe's); with --resume, the "
                                            "new base rate from the next step on")
    p.add_argument("--size", type=int, help="train and validate at size x size (default: the recipe's)")
    p.add_argument("--dropout", type=float, dest="drop_rate", help="dropout rate (default: the recipe's)")
    p.add_argument("--warmup-steps", type=int, help="linear warm-up steps (default: the recipe's)")
    p.add_argument("--patience", type=int, help="stop after this many epochs without a better validation "
                                                "figure (default: the recipe's)")
    p.add_argument("--head-init", choices=HEAD_INITS,
                   help="how a run from scratch starts its classifier: reference (the authors' Xavier init) or "
                        f"prior (every pixel at p(changed) {CHANGED_PRIOR}; rtd_edge.network.start_at_prior) "
                        "(default: the recipe's)")
    p.add_argument("--dice", choices=DICE_SCOPES,
                   help="the loss's soft Dice term summed over the whole batch (the reference's) or per sample "
                        "and averaged, as the paper's mIoU averages over samples; alarm: per sample, and a pair "
                        "where nothing changed scored by the pixels it marks changed (a 100-pixel false region "
                        "costs it half) (default: the recipe's)")
    p.add_argument("--augment", choices=AUGMENTS,
                   help="paper: photometric jitter, a shift and a flip of the whole pair; robot: also pairs of "
                        "one photo twice with an empty mask, and the current photo with its mask moved by a "
                        "small homography (a robot's pose error) (default: paper)")
    p.add_argument("--align", action="store_true", default=None,
                   help="register each current photo to its goal first, as `rtd-edge infer --align` shows a pair to "
                        "the network (runtime/align.py), its mask moved alike: a model for --align. Robot-profile "
                        "datasets only: the paper profile's labels join the goal's and the current's frames")
    p.add_argument("--init", type=checkpoint_argument,
                   help="start from these weights (a checkpoint, or a bundled model by name), e.g. a run's best.pt")
    p.add_argument("--seed", type=int, help="seed of the weights, the order and the augmentations (default: 0)")
    p.add_argument("--max-train-samples", type=int, help="use only the first N training samples")
    p.add_argument("--max-val-samples", type=int, help="use only the first N validation samples")
    p.add_argument("--epoch-samples", type=int,
                   help="an epoch of N training samples, a validation after each, the epochs walking the split "
                        "pass after pass: a large split is seen once before any sample twice (default: an "
                        "epoch is one pass)")
    p.add_argument("--workers", type=int, default=1, help="data-loading processes")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction,
                   help="bfloat16 autocast where the CPU computes it natively (AMX or AVX512-BF16), which "
                        "trains faster; elsewhere training stays float32, as emulated bfloat16 is slower "
                        "(benchmarks/train_speed.md) (default: --bf16)")
    p.add_argument("--checkpoint-minutes", type=float, default=10.0,
                   help="write state.pt inside an epoch at least this often")
    p.add_argument("--stop-after-steps", type=int, help="write state.pt and stop after N steps (resume later)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last state.pt: options that say what the run is "
                        "(--variant, --recipe, --size, --batch-size, --data, ...) may be left out; given, they "
                        "must be the run's (--lr excepted: a new base rate)")
    p.set_defaults(func=run)


# The files rtd_edge/training writes into the run folder.
RUN_FILES = ("state.pt", "best.pt", "log.jsonl", "curves.png")

POSITIVE = ("epochs", "batch_size", "val_batch_size", "patience", "max_train_samples", "max_val_samples",
            "epoch_samples", "stop_after_steps", "size")


def run(args: argparse.Namespace) -> int:
    from rtd_edge.errors import require_torch

    require_torch("train")
    from rtd_edge.errors import InputError
    from rtd_edge.training.memory import keep_freed_memory
    from rtd_edge.training.loop import train
    from rtd_edge.training.settings import TrainSettings

    for name in POSITIVE:
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    if args.size is not None and args.size % 32:
        raise InputError(f"--size must be a multiple of 32 (the encoder's stride), got {args.size}")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        raise InputError(f"--lr must be a positive finite number, got {args.lr}")
    if args.workers < 0:
        raise InputError(f"--workers must be at least 0 (0 loads data in the training process), got {args.workers}")
    if args.drop_rate is not None and not 0 <= args.drop_rate < 1:
        raise InputError(f"--dropout must be in [0, 1), got {args.drop_rate}")
    if args.warmup_steps is not None and args.warmup_steps < 0:
        raise InputError(f"--warmup-steps must be at least 0, got {args.warmup_steps}")
    if not args.checkpoint_minutes > 0:   # refuses NaN too
        raise InputError(f"--checkpoint-minutes must be positive, got {args.checkpoint_minutes}")
    check_run_folder(args)
    given = {
        "data": args.data[0], "more_data": tuple(args.data[1:]), "augment": args.augment, "align": args.align,
        "out": args.out,
        "variant": args.variant, "recipe": args.recipe, "epochs": args.epochs, "batch_size": args.batch_size,
        "val_batch_size": args.val_batch_size, "lr": args.lr, "size": args.size, "drop_rate": args.drop_rate,
        "warmup_steps": args.warmup_steps, "patience": args.patience, "head_init": args.head_init,
        "dice": args.dice, "init": None if args.init is None else str(args.init), "seed": args.seed,
        "max_train_samples": args.max_train_samples,
        "max_val_samples": args.max_val_samples, "epoch_samples": args.epoch_samples, "bf16": args.bf16,
        "workers": args.workers, "checkpoint_every_s": 60 * args.checkpoint_minutes,
        "stop_after_steps": args.stop_after_steps,
    }
    given = {name: value for name, value in given.items() if value is not None}   # the rest: TrainSettings'
    settings = TrainSettings(**given)
    keep_freed_memory()                  # each step reuses the pages the last one freed
    summary = train(settings, resume=args.resume, new_lr=args.lr if args.resume else None, given=set(given))
    if summary["main"]:
        best = "none yet" if summary["best_epoch"] is None else (
            f"epoch {summary['best_epoch']} ({summary['select']} {summary['best_value']:.4f})")
        print(f"stopped ({summary['stopped']}) after {len(summary['history'])} epochs, "
              f"{summary['samples_seen']} samples; best {best}; run folder {args.out}")
    return 0


def check_run_folder(args: argparse.Namespace) -> None:
    """Before any work: --out can be written, lies outside --data and is not --init; without --resume it
    holds no run files (with state.pt, training itself says to resume)."""
    from pathlib import Path

    from rtd_edge.errors import InputError
    from rtd_edge.files.outputs import check_outputs

    out = Path(args.out)
    check_outputs([out / name for name in RUN_FILES], folders=[out], inputs=[args.init],
                  input_dirs=args.data)
    if args.resume or (out / "state.pt").exists():
        return
    for name in RUN_FILES:
        if (out / name).exists():
            raise InputError(f"{out / name}: is there without a state.pt to resume from; choose another --out")
