"""The paper's Table 2 on our data: CSCDNet and the paper's network with its three ablations, trained alike.

    python -m rtd_edge.benchmarks.table2 run   --data DATA --work DIR [--networks ...] [--seeds 1 2] [--jobs 2]
    python -m rtd_edge.benchmarks.table2 table --work DIR [--latency] [-o benchmarks/table2.md]

``run`` trains every network x seed that is not done yet under one recipe and budget (``RECIPE``: the
cpu recipe at 128x128, the same first train samples, the same schedule, samples seen and selection by
validation mIoU), resuming a run that was stopped, then evaluates its best checkpoint on the test split
(``rtd-edge eval``: masks at the split's 256x256, the network at the size it was trained at). ``--jobs``
runs go side by side, one thread each. ``table`` writes the markdown table: mean +- std over seeds of
test F1 and mIoU, the paper's figures beside them, parameters, multiply-adds, with ``--latency`` the
runtime's latency (exported to ONNX, ``--backend auto``, 2 threads: run it on quiet cores) and the compute
each run took. Every run's folder
holds its log and its ``test.json``; the commands are printed as they start.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

NETWORKS = ("cscdnet", "resblock", "no-ca", "ca-sa", "paper")   # the paper's row order
# The paper's Table 2 (its data): F1 and mIoU, mean and std where it gives them.
PAPER = {"pixel difference": (34.1, None, 1.8, None), "cscdnet": (76.8, 2.5, 42.0, 4.4),
         "resblock": (72.9, 0.5, 35.2, 0.8), "no-ca": (76.4, 0.3, 41.7, 0.7), "ca-sa": (77.9, 2.3, 44.2, 4.3),
         "paper": (80.3, 0.2, 48.6, 0.5)}
ROWS = {"cscdnet": "CSCDNet", "resblock": "(i) Res blocks, CA", "no-ca": "(ii) serial blocks, no CA",
        "ca-sa": "(iii) serial blocks, CA + SA", "paper": "(iv) serial blocks, CA (the paper's network)"}
# One recipe and budget for all: 2 epochs over the first 6,000 train samples (12,000 seen), batch 16. Half
# of it (4,000 seen) left (i) below pixel difference (test mIoU 9.3 against 13.6, one seed): too few to rank.
RECIPE = ["--recipe", "cpu", "--size", "128", "--max-train-samples", "6000", "--epochs", "2",
          "--warmup-steps", "50", "--max-val-samples", "300", "--no-bf16", "--workers", "0",
          "--checkpoint-minutes", "5"]


def rtd_edge(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtd_edge", *args]


def run_folder(work: Path, network: str, seed: int) -> Path:
    return work / f"{network}-s{seed}"


def train_and_evaluate(data: Path, work: Path, network: str, seed: int, threads: int) -> None:
    out = run_folder(work, network, seed)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    if not (out / "test.json").is_file():
        if not _trained(out):
            command = rtd_edge("train", "--data", str(data), "--variant", network, "--seed", str(seed),
                               *RECIPE, "--out", str(out), *(["--resume"] if (out / "state.pt").is_file() else []))
            _run(command, out.with_suffix(".log"), env)
        _run(rtd_edge("eval", "--model", str(out / "best.pt"), "--data", str(data), "--split", "test",
                      "--backend", "torch", "--threads", str(threads), "--json", str(out / "test.json")),
             out.with_suffix(".log"), env)


def _trained(out: Path) -> bool:
    log = out / "log.jsonl"
    return log.is_file() and any(json.loads(line)["epoch"] == 2 for line in log.read_text().splitlines())


def _run(command: list[str], log: Path, env: dict) -> None:
    print(" ".join(command[2:]), flush=True)
    with open(log, "a") as f:
        subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, env=env, check=True)


def latency_ms(run: Path, work: Path) -> float:
    """End-to-end p50 of the run's network exported to ONNX, on --backend auto, 2 threads (cached in the run)."""
    cached = run / "latency.json"
    if not cached.is_file():
        onnx = work / f"{run.name}.onnx"
        if not onnx.is_file():
            subprocess.run(rtd_edge("export", str(run / "best.pt"), "-o", str(onnx)), check=True)
        report = work / f"{run.name}.bench.json"
        subprocess.run(rtd_edge("bench", "--model", str(onnx), "--threads", "2", "--runs", "30", "--json",
                                str(report)), check=True, stdout=subprocess.DEVNULL)
        rows = json.loads(report.read_text())["results"]
        auto = next(r for r in rows if r["default"] and not r["goal_cached"])
        cached.write_text(json.dumps({"p50_ms": auto["p50_ms"], "ran_on": auto["name"]}))
    return json.loads(cached.read_text())["p50_ms"]


def _mean_std(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.1f} (1 seed)" if values else "-"
    return f"{statistics.mean(values):.1f} +- {statistics.stdev(values):.1f}"


def _paper(figures: tuple) -> str:
    f1, f1_std, miou, miou_std = figures
    return " / ".join(f"{v:.1f}" + (f" +- {s:.1f}" if s is not None else "")
                      for v, s in ((f1, f1_std), (miou, miou_std)))


def table(work: Path, networks: tuple[str, ...], seeds: list[int], latency: bool) -> str:
    import torch

    from rtd_edge.checkpoint import load_model
    from rtd_edge.complexity import count_macs, count_parameters

    head = ("| network | test F1 | test mIoU | seeds | the paper's F1 / mIoU | parameters | multiply-adds "
            "(128x128) | latency (auto, 2 threads) | compute per run (CPU hours) |\n"
            "|---|---:|---:|---:|---|---:|---:|---:|---:|")
    rows, pixel = [], None
    for network in networks:
        runs = [r for r in (run_folder(work, network, s) for s in seeds) if (r / "test.json").is_file()]
        if not runs:
            rows.append(f"| {ROWS[network]} | not run yet | | 0 | {_paper(PAPER[network])} | | | | |")
            continue
        reports = [json.loads((r / "test.json").read_text()) for r in runs]
        pixel = pixel or reports[0]["pixel_difference"]
        model = load_model(runs[0] / "best.pt").eval()
        with torch.no_grad():
            macs = count_macs(model, (128, 128))["total"] / 1e9
        hours = [json.loads((r / "log.jsonl").read_text().splitlines()[-1])["cpu_s"] / 3600 for r in runs]
        rows.append(f"| {ROWS[network]} | {_mean_std([x['model']['f1'] for x in reports])} | "
                    f"{_mean_std([x['model']['miou'] for x in reports])} | {len(runs)} | {_paper(PAPER[network])} | "
                    f"{count_parameters(model) / 1e6:.1f} M | {macs:.2f} G | "
                    f"{f'{latency_ms(runs[0], work):.1f} ms' if latency else '-'} | "
                    f"{statistics.mean(hours):.2f} |")
    if pixel:
        rows.insert(0, f"| pixel difference (threshold {pixel['threshold']}, from the valid split) | "
                       f"{pixel['f1']:.1f} | {pixel['miou']:.1f} | - | {_paper(PAPER['pixel difference'])} | "
                       "- | - | - | - |")
    return "\n".join([head, *rows])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=("run", "table"))
    parser.add_argument("--data", type=Path, help="run: the dataset folder")
    parser.add_argument("--work", type=Path, required=True, help="the run folders (outside the work tree)")
    parser.add_argument("--networks", nargs="+", choices=NETWORKS, default=list(NETWORKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side, one thread each")
    parser.add_argument("--latency", action="store_true", help="table: export and time each network (quiet cores)")
    parser.add_argument("-o", "--output", type=Path, help="write the table here (default: print it)")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.step == "run":
        if args.data is None:
            parser.error("run needs --data")
        todo = [(n, s) for s in args.seeds for n in args.networks]   # every network's first seed first
        with ThreadPoolExecutor(args.jobs) as pool:
            for done in [pool.submit(train_and_evaluate, args.data, args.work, n, s, 1) for n, s in todo]:
                done.result()
        return
    text = table(args.work, tuple(args.networks), args.seeds, args.latency)
    if args.output:
        args.output.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
