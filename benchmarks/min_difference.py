"""What ``--min-difference`` keeps and drops, value by value, on dataset splits: the sweep behind its default.

    python -m rtd_edge.benchmarks.min_difference --data ~/rtd-work/robot --align [--data ~/rtd-work/paper]
        [--model small] [--split valid] [--values 0 6 12 24 32] [--json sweep.json]
    python -m rtd_edge.benchmarks.min_difference --cost [--model small] [--runs 300]

For each value, ``rtd-edge eval``'s own figures (``rtd_edge.evaluation.report``) with that ``min_difference``:
the mIoU over the pairs where something moved, the no-change pairs with a region of 100 pixels or more, and
each goal and each current against itself (``--identical``). ``--align`` registers the pairs of a dataset of
the robot profile (the paper profile's labels join two frames: its pairs are detected as they are). The
default, ``runtime/regions.py: MIN_DIFFERENCE``, is a value inside the flat stretch on every split.

``--cost`` times what the check adds to a pair, side by side (``rtd_edge.runtime.timing``): on the reference
fixture's pair at 256 x 256, ``drop_alike_regions`` on the mask the model marks there and on a mask of every pixel, beside ``drop_specks``
on the same mask and beside ``detect`` with the check off and on (the goal encoded once where the model has
goal-caching graphs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.evaluation.report import evaluate, evaluate_identical
from rtd_edge.model.contract import reference_pair
from rtd_edge.runtime import open_detector
from rtd_edge.runtime.cpu import cpu_features, cpu_model
from rtd_edge.runtime.regions import MIN_DIFFERENCE, SMALLEST_TARGET_PX, drop_alike_regions, drop_specks
from rtd_edge.runtime.timing import time_interleaved
from rtd_edge.training.reporting import dataset_identity


def sweep(detector, data: Path, split: str, values: list[float], align: bool) -> list[dict]:
    rows = []
    for value in values:
        ev = evaluate(detector, data, split, progress=False, align=align, min_difference=value)
        identical = evaluate_identical(detector, data / split, progress=False, align=align, min_difference=value)
        no_change = ev.false_alarms["model"]["no_change"]
        changed = ev.model["changed_pairs"] or ev.model
        rows.append({"min_difference": value, "changed_miou": changed["miou"], "changed_f1": changed["f1"],
                     "no_change_pairs": no_change["pairs"], "no_change_with_region": no_change["with_region"],
                     "identical_pairs": identical["pairs"], "identical_with_region": identical["with_region"]})
    return rows


def cost(detector, runs: int) -> None:
    goal, current = (cv2.imread(str(path)) for path in reference_pair())
    cached = detector.caches_goals
    features = detector.encode_goal(goal) if cached else goal   # a robot's way where the model has the graphs
    mask = detector.detect(goal, current, min_difference=0).mask
    everything = np.ones_like(mask)
    how = "goal cached" if cached else "pair"
    calls = {
        "drop_alike_regions": lambda: drop_alike_regions(mask, goal, current, MIN_DIFFERENCE),
        "drop_alike_regions, every pixel marked (the worst case)": lambda: drop_alike_regions(
            everything, goal, current, MIN_DIFFERENCE),
        "drop_specks (beside it)": lambda: drop_specks(mask, SMALLEST_TARGET_PX),
        f"detect, {how}, check off": lambda: detector.detect(features, current, min_difference=0),
        f"detect, {how}, check on": lambda: detector.detect(features, current),
    }
    stats = time_interleaved(list(calls.values()), runs)
    print(f"{cpu_model()} ({' '.join(cpu_features()) or 'no listed speed features'}); {detector.runs_on}; "
          f"the mask: {int(mask.sum())} pixels, {runs} runs\n")
    print("| call | median ms |\n|---|---:|")
    for name, stat in zip(calls, stats):
        print(f"| {name} | {stat.p50_ms:.3f} |")
    print(f"\ncheck on / off: {stats[4].p50_ms / stats[3].p50_ms:.3f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="small")
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--data", type=Path, action="append", default=[], help="a dataset folder (repeatable)")
    parser.add_argument("--split", default="valid")
    parser.add_argument("--values", type=float, nargs="+", default=[0, 6, 12, 24, 32])
    parser.add_argument("--align", action="store_true", help="register the robot profile's pairs first")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--cost", action="store_true", help="time the check instead (a quiet machine)")
    parser.add_argument("--runs", type=int, default=300)
    args = parser.parse_args(argv)
    detector = open_detector(args.model, backend=args.backend)
    if args.cost:
        cost(detector, args.runs)
        return
    if not args.data:
        parser.error("--data is required (or --cost)")
    results = {}
    for data in args.data:
        align = args.align and dataset_identity(data).get("profile") == "robot"
        rows = sweep(detector, data, args.split, args.values, align)
        results[str(data)] = {"align": align, "rows": rows}
        print(f"\n{data} ({args.split}{', --align' if align else ''}), {args.model} on {detector.runs_on}\n")
        print("| --min-difference | changed pairs mIoU / F1 | no-change pairs with a region "
              "| identical pairs with a region |")
        print("|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['min_difference']:g} | {r['changed_miou']:.2f} / {r['changed_f1']:.2f} | "
                  f"{r['no_change_with_region']} of {r['no_change_pairs']} | "
                  f"{r['identical_with_region']} of {r['identical_pairs']} |")
    if args.json:
        args.json.write_text(json.dumps({"model": args.model, "split": args.split, "results": results}, indent=1))


if __name__ == "__main__":
    main()
