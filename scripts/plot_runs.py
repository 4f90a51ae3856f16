"""Validation mIoU of training runs against samples seen and against wall time, one line per run.

    .venv/bin/python scripts/plot_runs.py -o model_card/training_curves.png \
        "128x128 (cpu recipe)=runs/cpu128" "256x256 fine-tune=runs/cpu256"
    .venv/bin/python scripts/plot_runs.py --separate --minutes -o budget.png \
        "128x128=runs/a" "128x128, then 256x256=runs/b128,runs/b256"

Each run is LABEL=FOLDER (its log.jsonl), or LABEL=FOLDER,FOLDER,... for a run continued with
--init in further folders. Without --separate each run continues the one before it too: pass
them in order and the later one's samples and time are counted on top. It also prints a
markdown table of each run's last epoch.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_history(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines() if line.strip()]


def chained(folders: list[str], samples0: float, seconds0: float, cpu0: float) -> list[dict]:
    """The epochs of a run and its continuations, samples, wall and CPU time counted on from the one before."""
    points = []
    for folder in folders:
        for h in read_history(Path(folder)):
            points.append({**h, "samples_seen": samples0 + h["samples_seen"], "wall_s": seconds0 + h["wall_s"],
                           "cpu_s": cpu0 + h.get("cpu_s", 0.0)})
        samples0, seconds0, cpu0 = (points[-1][k] for k in ("samples_seen", "wall_s", "cpu_s"))
    return points


def table(runs: list[tuple[str, list[dict]]]) -> str:
    lines = ["| run | samples seen | wall (min) | CPU-s | size | val mIoU | val F1 |", "|---|---:|---:|---:|---:|---:|---:|"]
    for label, points in runs:
        p = points[-1]
        lines.append(f"| {label} | {p['samples_seen']:,.0f} | {p['wall_s'] / 60:.1f} | {p['cpu_s']:,.0f} "
                     f"| {p['size']} | {p['val_miou']:.1f} | {p['val_f1']:.1f} |")
    return "\n".join(lines)


def main() -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rtd_edge.files.outputs import atomic_path

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="LABEL=RUN_FOLDER[,CONTINUATION_FOLDER...], in training order")
    p.add_argument("-o", "--out", required=True, help="PNG to write")
    p.add_argument("--separate", action="store_true", help="each run from zero instead of continuing the last")
    p.add_argument("--minutes", action="store_true", help="wall time in minutes instead of hours")
    args = p.parse_args()

    unit, per = ("minutes", 60) if args.minutes else ("hours", 3600)
    fig, (by_samples, by_time) = plt.subplots(1, 2, figsize=(11, 4))
    runs = []
    start = (0.0, 0.0, 0.0)
    for spec in args.runs:
        label, _, folders = spec.partition("=")
        points = chained(folders.split(","), *start)
        runs.append((label, points))
        miou = [h["val_miou"] for h in points]
        by_samples.plot([h["samples_seen"] / 1000 for h in points], miou, "o-", label=label)
        by_time.plot([h["wall_s"] / per for h in points], miou, "o-", label=label)
        if not args.separate:
            start = tuple(points[-1][k] for k in ("samples_seen", "wall_s", "cpu_s"))
    by_samples.set_xlabel("training samples seen (thousands)")
    by_time.set_xlabel(f"training wall time on 2 CPU cores ({unit})")
    for ax in (by_samples, by_time):
        ax.set_ylabel("validation mIoU (%)"), ax.grid(alpha=0.3), ax.legend()
    fig.tight_layout()
    with atomic_path(args.out) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    print(table(runs))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
