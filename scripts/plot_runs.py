"""Validation mIoU of training runs against samples seen and against wall time, one line per run.

    .venv/bin/python scripts/plot_runs.py -o models/training_curves.png \
        "128x128 (cpu recipe)=runs/cpu128" "256x256 fine-tune=runs/cpu256"

Each run is LABEL=FOLDER (its log.jsonl). A run started with --init from another continues that
run's curve: pass them in order and the later one's samples and time are counted on top.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_history(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines() if line.strip()]


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rtd_edge.fileio import atomic_path

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="LABEL=RUN_FOLDER, in training order")
    p.add_argument("-o", "--out", required=True, help="PNG to write")
    p.add_argument("--separate", action="store_true", help="each run from zero instead of continuing the last")
    args = p.parse_args()

    fig, (by_samples, by_time) = plt.subplots(1, 2, figsize=(11, 4))
    samples0 = hours0 = 0.0
    for spec in args.runs:
        label, _, folder = spec.partition("=")
        history = read_history(Path(folder))
        seen = [samples0 + h["samples_seen"] / 1000 for h in history]
        hours = [hours0 + h["wall_s"] / 3600 for h in history]
        miou = [h["val_miou"] for h in history]
        by_samples.plot(seen, miou, "o-", label=label)
        by_time.plot(hours, miou, "o-", label=label)
        if not args.separate:
            samples0, hours0 = seen[-1], hours[-1]
    by_samples.set_xlabel("training samples seen (thousands)")
    by_time.set_xlabel("training wall time on 2 CPU cores (hours)")
    for ax in (by_samples, by_time):
        ax.set_ylabel("validation mIoU (%)"), ax.grid(alpha=0.3), ax.legend()
    fig.tight_layout()
    with atomic_path(args.out) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
