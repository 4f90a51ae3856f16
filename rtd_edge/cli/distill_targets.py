"""``rtd-edge distill-targets``: a teacher's soft change probabilities on dataset splits, for ``train --teacher``."""

from __future__ import annotations

import argparse
from pathlib import Path

from rtd_edge.cli import MODEL_HELP, model_argument


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.runtime.backends import add_arguments

    p = sub.add_parser("distill-targets", help="a teacher model's soft targets on a dataset, for train --teacher",
                       description="Run a teacher model over dataset splits once and store its change "
                                   "probabilities (uint8, the dataset's image size) for distilling a smaller "
                                   "network: rtd-edge train --teacher DIR.")
    p.add_argument("--model", type=model_argument, default="paper",
                   help=f"the teacher: {MODEL_HELP} or a checkpoint")
    p.add_argument("--data", type=Path, required=True, help="dataset folder (SPLIT/{goal,current,mask}/)")
    p.add_argument("--splits", nargs="+", default=["train"], help="splits to label (default: train)")
    p.add_argument("-o", "--out", type=Path, required=True, help="folder for SPLIT.npy and targets.json")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.files.inputs import sha256_of
    from rtd_edge.training.teacher import TARGETS_FILE, write_soft_targets
    from rtd_edge.errors import InputError
    from rtd_edge.files.outputs import check_outputs
    from rtd_edge.model.files import files_read_by
    from rtd_edge.runtime.backends import open_detector

    if not args.data.is_dir():
        raise InputError(f"{args.data}: no such dataset folder")
    outputs = [args.out / f"{split}.npy" for split in args.splits] + [args.out / TARGETS_FILE]
    check_outputs(outputs, folders=[args.out], inputs=files_read_by(args.model), input_dirs=[args.data])
    detector = open_detector(args.model, args.threads, args.backend, args.precision)
    teacher = {"model": args.model.name, "sha256": sha256_of(args.model), "ran_on": detector.runs_on}
    write_soft_targets(detector, args.data, args.out, tuple(args.splits), teacher, progress=print)
    return 0
