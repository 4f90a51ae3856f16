"""Where one model fails that another does not, from two ``rtd-edge eval -o REPORT`` folders.

    python scripts/compare_failures.py REPORT_A REPORT_B [--below 10]

Reads each folder's per_sample.csv (name, IoU, failure causes) and prints a markdown table: how
many samples B fails (IoU below --below) that A does not, and the other way round, by cause
(a sample counts under every cause that applies; causes as B's, or A's, report names them).
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path


def read(report: Path) -> dict[str, tuple[float, list[str]]]:
    with open(report / "per_sample.csv", newline="") as f:
        return {row["name"]: (float(row["iou"]), row["errors"].split()) for row in csv.DictReader(f)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--below", type=float, default=10.0, help="IoU (percent) under which a sample failed")
    args = p.parse_args()
    a, b = read(args.a), read(args.b)
    names = sorted(set(a) & set(b))
    only_b = [n for n in names if b[n][0] < args.below <= a[n][0]]
    only_a = [n for n in names if a[n][0] < args.below <= b[n][0]]
    causes_b = Counter(c for n in only_b for c in b[n][1])
    causes_a = Counter(c for n in only_a for c in a[n][1])
    print(f"| cause | {args.b.name} fails, {args.a.name} does not | {args.a.name} fails, {args.b.name} does not |")
    print("|---|---:|---:|")
    print(f"| samples | {len(only_b)} | {len(only_a)} |")
    for cause in sorted(set(causes_a) | set(causes_b)):
        print(f"| {cause.replace('_', ' ')} | {causes_b[cause]} | {causes_a[cause]} |")


if __name__ == "__main__":
    main()
