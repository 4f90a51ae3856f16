"""``rtd-edge eval``: the paper's metrics on a dataset split, beside the pixel-difference baseline."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtd_edge.cli import (DEFAULT_MODEL_HELP, MODEL_HELP, add_min_difference_argument, model_argument,
                          settle_min_difference)


def register(sub: argparse._SubParsersAction) -> None:
    from rtd_edge.evaluation.false_alarms import DEFAULT_MIN_AREA
    from rtd_edge.runtime.backends import add_arguments

    p = sub.add_parser("eval", help="mIoU and F1 on a dataset split, beside the pixel-difference baseline",
                       description="Run a model over a dataset split and print the paper's metrics (mIoU, "
                                   "precision, recall, F1) beside the pixel-difference baseline, whose threshold "
                                   "is tuned on the valid split; -o adds an error analysis.")
    p.add_argument("--model", type=model_argument, help=f"{MODEL_HELP} (no torch needed) or a checkpoint "
                                                        f"{DEFAULT_MODEL_HELP}")
    p.add_argument("--data", type=Path, required=True, help="dataset folder (SPLIT/{goal,current,mask}/)")
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--json", type=Path, help="write the figures as JSON")
    p.add_argument("-o", "--out", dest="report", type=Path, help="folder for report.md, samples.png and per_sample.csv")
    p.add_argument("--threshold", type=float, help="changed where the probability exceeds T (default: argmax)")
    p.add_argument("--min-area", metavar="N", type=int, default=DEFAULT_MIN_AREA,
                   help="false alarms: count regions of N pixels or more, as infer --min-area keeps them "
                        "(mIoU and F1 are of the whole mask)")
    add_min_difference_argument(p)
    p.add_argument("--identical", action="store_true",
                   help="also run each sample's goal against itself and current against itself: every region "
                        "there is a false alarm")
    p.add_argument("--align", action="store_true",
                   help="register each current image to its goal before detecting (as infer --align)")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtd_edge.model.files import files_read_by, model_label
    from rtd_edge.runtime.backends import open_detector
    from rtd_edge.errors import InputError
    from rtd_edge.evaluation.report import evaluate, evaluate_identical, markdown, write_report
    from rtd_edge.runtime.detector import check_min_area
    from rtd_edge.files.outputs import OutputSet, check_outputs, write_text_atomic

    if not args.data.is_dir():
        raise InputError(f"{args.data}: no such dataset folder")
    check_min_area(args.min_area)
    settle_min_difference(args)
    check_outputs([args.json] if args.json else [], folders=[args.report] if args.report else [],
                  inputs=files_read_by(args.model), input_dirs=[args.data])
    detector = open_detector(args.model, args.threads, args.backend, args.precision)
    model_name = model_label(detector.name)   # a bundled model by its name (small, paper), a file by its own
    ev = evaluate(detector, args.data, args.split, args.threshold, min_area=args.min_area, align=args.align,
                  min_difference=args.min_difference)
    if args.identical:
        ev.identical = evaluate_identical(detector, args.data / args.split, args.threshold, min_area=args.min_area,
                                          align=args.align, min_difference=args.min_difference)
    print(markdown(ev, model_name))
    print(f"ran on {detector.runs_on}")
    with OutputSet():   # the JSON and the report, both or neither
        if args.json:
            payload = {**ev.to_dict(), "model_path": detector.name, "model_name": model_name, "data": str(args.data),
                       "threshold": args.threshold, "min_difference": args.min_difference,
                       "align": args.align, "ran_on": detector.runs_on}
            write_text_atomic(args.json, json.dumps(payload, indent=2) + "\n")
        if args.report:
            write_report(ev, detector, args.data, args.report, model_name,
                         {"threshold": args.threshold, "align": args.align, "min_difference": args.min_difference})
    if args.report:
        print(f"report in {args.report}")
    return 0
