"""``rtd-edge make-dataset -o OUT``: generate the simulated rearrangement dataset (needs ``[sim]``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rtd_edge.errors import InputError
from rtd_edge.sim import PROFILES

# The paper's split sizes.
DEFAULT_COUNTS = {"train": 10000, "valid": 1000, "test": 1000}


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "make-dataset", help="render a simulated rearrangement dataset (pybullet)",
        description="Render rooms in their goal state, rearrange them, render again from a yaw "
                    "perturbed by +-2 degrees (--profile robot: a robot's return pose, light and camera), "
                    "and write the change masks. Re-running completes a "
                    "partial output; the same seed gives the same bytes.")
    parser.add_argument("-o", "--out", type=Path, required=True, metavar="OUT", help="output folder")
    for split, n in DEFAULT_COUNTS.items():
        parser.add_argument(f"--{split}", type=int, default=n, metavar="N",
                            help=f"samples in the {split} split (0 skips it)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed")
    parser.add_argument("--profile", choices=PROFILES, default="paper",
                        help="paper: the pair differs by the paper's +-2 degree yaw alone; robot: a robot's "
                             "return pose (yaw +-5, pitch and roll +-2 degrees, +-10 cm, +-3 cm high), a change "
                             "of light, camera effects on each photo, and 10 %% pairs with nothing moved")
    parser.add_argument("--no-change-share", type=float, default=None, metavar="S",
                        help="robot profile: the share of pairs with nothing moved (default 0.10; 0.05 are one "
                             "photo twice whatever S, the rest nuisance only): a set of false alarms to train on")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--preview", action="store_true", help="also write OUT/preview.png, a contact sheet")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        import pybullet  # noqa: F401
    except ImportError:
        raise InputError("pybullet is not installed: install the simulator extra, pip install 'rtd-edge[sim]'") from None
    from rtd_edge.sim import make_dataset

    counts = {split: getattr(args, split) for split in DEFAULT_COUNTS}
    stats = make_dataset(args.out, counts, seed=args.seed, workers=args.workers, preview=args.preview,
                         profile=args.profile, no_change_share=args.no_change_share)
    print(f"{args.out}: {sum(counts.values())} samples; statistics in {args.out / 'dataset.json'}")
    all_stats = stats["statistics"]["all"]
    print(f"targets per kind: {all_stats['targets_per_kind']}; mean mask cover {all_stats['mask_cover']['mean']:.4f}")
    preview = args.out / "preview.png"
    if args.preview and preview.is_file():
        print(f"preview in {preview}")
    return 0
