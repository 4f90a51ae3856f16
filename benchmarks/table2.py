"""The paper's Table 2 on our data: CSCDNet and the paper's network with its three ablations, trained alike.

    python -m rtd_edge.benchmarks.table2 run   --data DATA --work DIR [--networks ...] [--seeds 1 2] [--jobs 2]
    python -m rtd_edge.benchmarks.table2 table [--latency] [-o table.md]
    python -m rtd_edge.benchmarks.table2 start --data DATA [--networks ...] [--seeds 1 2]
    python -m rtd_edge.benchmarks.table2 page  [--data DATA]       # benchmarks/table2.md's generated blocks anew

``run`` trains every network x seed that has no record yet under one recipe and budget (``RECIPE``: the
cpu recipe at 128x128 with the classifier started at the class prior, the same first train samples, the
same schedule, samples seen and selection by validation mIoU), resuming a run that was stopped, then
evaluates its best checkpoint on the test split (``rtd-edge eval``: masks at the split's 256x256, the
network at the size it was trained at) and writes the run's record (``RECORDS``: test and validation
figures, compute, CPU, data identity, the commands). The records are committed: a finished run outlives
the machine it ran on, its run folder (log, checkpoints) does not have to. ``--jobs`` runs go side by
side, one thread each. ``table`` writes the markdown table from the records: mean +- std over seeds of
test F1 and mIoU, the paper's figures beside them, parameters and multiply-adds of each network, the
runtime's latency from ``RECORDS/latency.json`` (``--latency`` measures it first: each network exported to
ONNX, ``--backend auto``, 2 threads; run it on quiet cores; the weights do not change it, so a freshly
initialised network is timed), the compute each run took, and a row per run beneath. ``start`` prints
where each run starts (its loss and mean p(changed) before the first step) with the reference's init and
with the recipe's prior, beside how far each run got. ``page`` refreshes the generated blocks of the page
(``PAGE``, written by hand around them): each block begins with a marker that holds the ``table`` or
``start`` arguments it was made with, ``<!-- table2 page: table --records ... -->``, and ends with
``<!-- table2 page: end -->``; ``start`` blocks only with ``--data``, as they need the valid split.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from datetime import date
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
# The classifier starts at the class prior: with the reference's init, the seed decided whether a run left
# all background within this budget (2 of 8 runs did not; their records: RECORDS/reference-init/).
SIZE = 128
RECIPE = ["--recipe", "cpu", "--size", str(SIZE), "--max-train-samples", "6000", "--epochs", "2",
          "--warmup-steps", "50", "--head-init", "prior", "--max-val-samples", "300", "--no-bf16", "--workers", "0",
          "--checkpoint-minutes", "5"]
HERE = Path(__file__).resolve().parent                       # benchmarks/: the records and the page
ROOT = HERE.parent                                           # the repository: where page markers' paths start
RECORDS = HERE / "table2_runs"                               # one JSON per finished run, committed
REFERENCE_INIT = RECORDS / "reference-init"                  # the same recipe's runs with the reference's init
START_SAMPLES = 32                                           # valid samples the starting points are measured on
LATENCY = "latency.json"                                     # in RECORDS: each network's latency, measured once
PAGE = HERE / "table2.md"                                    # the page: hand-written around generated blocks
# A generated block of the page: its marker (the step and its arguments), the block, its end marker.
BLOCK = re.compile(r"(<!-- table2 page: (?P<step>table|start)(?P<args>[^>]*?) -->\n)(?P<body>.*?)"
                   r"(<!-- table2 page: end -->)", re.S)


def rtd_edge(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtd_edge", *args]


def run_folder(work: Path, network: str, seed: int) -> Path:
    return work / f"{network}-s{seed}"


def record_path(records: Path, network: str, seed: int) -> Path:
    return records / f"{network}-s{seed}.json"


def train_and_evaluate(data: Path, work: Path, records: Path, network: str, seed: int, threads: int) -> None:
    if record_path(records, network, seed).is_file():
        return
    out = run_folder(work, network, seed)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    if not (out / "test.json").is_file():
        if not _trained(out):
            resume = ["--resume"] if (out / "state.pt").is_file() else []
            _run(rtd_edge(*train_args(data, out, network, seed), *resume), out.with_suffix(".log"), env)
        _run(rtd_edge(*eval_args(data, out, threads)), out.with_suffix(".log"), env)
    write_record(record_path(records, network, seed), data, out, network, seed)


def train_args(data, out, network: str, seed: int) -> list[str]:
    return ["train", "--data", str(data), "--variant", network, "--seed", str(seed), *RECIPE, "--out", str(out)]


def eval_args(data, out, threads) -> list[str]:
    return ["eval", "--model", f"{out}/best.pt", "--data", str(data), "--split", "test", "--backend", "torch",
            "--threads", str(threads), "--json", f"{out}/test.json"]


def write_record(path: Path, data: Path, out: Path, network: str, seed: int) -> None:
    """The run's figures and how to make them again, without this machine's paths (DATA, RUN stand for them)."""
    from rtd_edge.files.outputs import write_text_atomic
    from rtd_edge.runtime.cpu import cpu_features, cpu_model
    from rtd_edge.training.reporting import dataset_identity

    test = json.loads((out / "test.json").read_text())
    history = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    record = {"network": network, "seed": seed, "date": date.today().isoformat(),
              "test": {k: test["model"][k] for k in ("f1", "miou")}, "pixel_difference": test["pixel_difference"],
              "valid_miou_best": max(row["val_miou"] for row in history),
              "samples_seen": history[-1]["samples_seen"], "cpu_s": history[-1]["cpu_s"],
              "cpu": cpu_model(), "cpu_features": cpu_features(), "data": dataset_identity(data),
              "commands": [" ".join(["rtd-edge", *train_args("DATA", "RUN", network, seed)]),
                           " ".join(["rtd-edge", *eval_args("DATA", "RUN", 1)])]}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")


def _trained(out: Path) -> bool:
    log = out / "log.jsonl"
    return log.is_file() and any(json.loads(line)["epoch"] == 2 for line in log.read_text().splitlines())


def _run(command: list[str], log: Path, env: dict) -> None:
    print(" ".join(command[2:]), flush=True)
    with open(log, "a") as f:
        subprocess.run(command, stdout=f, stderr=subprocess.STDOUT, env=env, check=True)


def network(name: str):
    from rtd_edge.model.config import RTDConfig
    from rtd_edge.network import build_network

    return build_network(RTDConfig.for_variant(name, input_size=(SIZE, SIZE))).eval()


def starting_points(data: Path, records: Path, networks: tuple[str, ...], seeds: list[int]) -> str:
    """Where each run starts, with the reference's init and with ``--head-init prior``: the network as ``rtd-edge
    train`` builds it (the seed, then build_model; BatchNorm on batch statistics, as in its first step) on the
    first START_SAMPLES valid samples at SIZE: its loss and mean p(changed), beside the best validation mIoU
    of the run's record under each init (REFERENCE_INIT's and ``records``'), where there is one."""
    import torch

    from rtd_edge.training.losses import rtd_loss
    from rtd_edge.training.batches import split_dataset
    from rtd_edge.training.loop import build_model
    from rtd_edge.training.settings import TrainSettings

    valid, _ = split_dataset(data, "valid", START_SAMPLES, augment=False, seed=0, size=SIZE)
    x, y = torch.utils.data.default_collate([valid[i] for i in range(len(valid))])[:2]
    lines = ["| run | reference init: loss, mean p(changed) | its best valid mIoU | prior: loss, mean p(changed) "
             "| its best valid mIoU |", "|---|---:|---:|---:|---:|"]
    for name in networks:
        for seed in seeds:
            cells = []
            for head_init, folder in (("reference", REFERENCE_INIT), ("prior", records)):
                torch.manual_seed(seed)
                model = build_model(TrainSettings(data=str(data), out="-", variant=name, recipe="cpu", size=SIZE,
                                                  seed=seed, head_init=head_init)).train()
                with torch.no_grad():
                    logits = model(x)
                record = record_path(folder, name, seed)
                best = f"{json.loads(record.read_text())['valid_miou_best']:.1f}" if record.is_file() else "-"
                cells += [f"{rtd_loss(logits, y).item():.2f}, {logits.softmax(1)[:, 1].mean().item():.2f}", best]
            lines.append(f"| {name} seed {seed} | {' | '.join(cells)} |")
    return "\n".join(lines)


def measure_latency(networks: tuple[str, ...], path: Path) -> None:
    """End-to-end p50 of each network exported to ONNX, on --backend auto, 2 threads, written to ``path`` with
    the CPU it was measured on (the table reads it from there: a measurement, kept like the runs' records)."""
    import tempfile

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network import settle_batch_norms
    from rtd_edge.files.outputs import write_text_atomic
    from rtd_edge.runtime.cpu import cpu_features, cpu_model

    measured = {"cpu": cpu_model(), "cpu_features": cpu_features(), "date": date.today().isoformat(),
                "size": SIZE, "p50_ms": {}, "ran_on": {}}
    with tempfile.TemporaryDirectory() as scratch:
        for name in networks:
            model, onnx, report = (Path(scratch) / f"{name}{suffix}" for suffix in (".pt", ".onnx", ".json"))
            save_checkpoint(model, settle_batch_norms(network(name)))   # else CSCDNet's logits fail verification
            subprocess.run(rtd_edge("export", str(model), "-o", str(onnx)), check=True, stdout=subprocess.DEVNULL)
            subprocess.run(rtd_edge("bench", "--model", str(onnx), "--threads", "2", "--runs", "30", "--json",
                                    str(report)), check=True, stdout=subprocess.DEVNULL)
            auto = next(r for r in json.loads(report.read_text())["results"] if r["default"] and not r["goal_cached"])
            measured["p50_ms"][name] = auto["p50_ms"]
            measured["ran_on"][name] = f"{auto['backend']} {auto['precision']}"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(measured, indent=1) + "\n")


def _latency(latency: dict | None, name: str) -> str:
    if latency is None or name not in latency["p50_ms"]:
        return "-"
    return f"{latency['p50_ms'][name]:.1f} ms ({latency['ran_on'][name]})"


def _run_row(record: dict) -> str:
    cpu = f"{record['cpu']} ({' '.join(record['cpu_features'])})"
    return (f"| {record['network']} seed {record['seed']} | {cpu} | {record['samples_seen']:,} | "
            f"{record['valid_miou_best']:.1f} | {record['test']['f1']:.1f} / {record['test']['miou']:.1f} | "
            f"{record['cpu_s'] / 3600:.2f} | {record['date']} |")


def _mean_std(values: list[float]) -> str:
    if len(values) < 2:
        return f"{values[0]:.1f} (1 seed)" if values else "-"
    return f"{statistics.mean(values):.1f} +- {statistics.stdev(values):.1f}"


def _paper(figures: tuple) -> str:
    f1, f1_std, miou, miou_std = figures
    return " / ".join(f"{v:.1f}" + (f" +- {s:.1f}" if s is not None else "")
                      for v, s in ((f1, f1_std), (miou, miou_std)))


def table(records: Path, networks: tuple[str, ...], seeds: list[int]) -> str:
    import torch

    from rtd_edge.network.complexity import count_macs, count_parameters

    head = (f"| network | test F1 | test mIoU | seeds | the paper's F1 / mIoU | parameters | multiply-adds "
            f"({SIZE}x{SIZE}) | latency (auto, 2 threads) | compute per run (CPU hours) |\n"
            "|---|---:|---:|---:|---|---:|---:|---:|---:|")
    rows, pixel, each = [], None, []
    latency = json.loads((records / LATENCY).read_text()) if (records / LATENCY).is_file() else None
    for name in networks:
        runs = [json.loads(p.read_text()) for p in (record_path(records, name, s) for s in seeds) if p.is_file()]
        pixel = pixel or (runs[0]["pixel_difference"] if runs else None)
        each += [_run_row(r) for r in runs]
        model = network(name)
        with torch.no_grad():
            macs = count_macs(model, (SIZE, SIZE))["total"] / 1e9
        figures = ([_mean_std([r["test"]["f1"] for r in runs]), _mean_std([r["test"]["miou"] for r in runs])]
                   if runs else ["not run yet", ""])
        hours = f"{statistics.mean(r['cpu_s'] for r in runs) / 3600:.2f}" if runs else ""
        rows.append(f"| {ROWS[name]} | {' | '.join(figures)} | {len(runs)} | {_paper(PAPER[name])} | "
                    f"{count_parameters(model) / 1e6:.1f} M | {macs:.2f} G | "
                    f"{_latency(latency, name)} | {hours} |")
    if pixel:
        rows.insert(0, f"| pixel difference (threshold {pixel['threshold']}, from the valid split) | "
                       f"{pixel['f1']:.1f} | {pixel['miou']:.1f} | - | {_paper(PAPER['pixel difference'])} | "
                       "- | - | - | - |")
    where = records.relative_to(ROOT) if records.is_relative_to(ROOT) else records
    notes = [f"\nEach run (`commands` in its record, {where}/NETWORK-sSEED.json):\n",
             "| run | trained on | samples seen | best valid mIoU | test F1 / mIoU | CPU hours | date |",
             "|---|---|---:|---:|---:|---:|---|", *each] if each else []
    if latency:
        notes.append(f"\nLatency ({LATENCY}): measured on {latency['cpu']} ({' '.join(latency['cpu_features'])}), "
                     f"{latency['date']}, 2 threads, each network at {latency['size']}x{latency['size']}, exported "
                     f"as initialised (the weights do not change its speed).")
    return "\n".join([head, *rows, *notes])


def refresh_page(text: str, data: Path | None) -> str:
    """The page with each generated block made anew by its marker's step and arguments (``start`` blocks
    only given ``data``: they are kept as they are without it)."""
    parser = _parser()

    def block(match: re.Match) -> str:
        args = parser.parse_args([match["step"], *shlex.split(match["args"])])
        if args.step == "start":
            if data is None:
                return match[0]
            body = starting_points(data, _records(args.records), tuple(args.networks), args.seeds)
        else:
            body = table(_records(args.records), tuple(args.networks), args.seeds)
        return f"{match[1]}{body}\n{match[5]}"

    return BLOCK.sub(block, text)


def _records(path: Path) -> Path:
    """A marker's --records, relative to the repository's root."""
    return path if path.is_absolute() else ROOT / path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=("run", "table", "start", "page"))
    parser.add_argument("--data", type=Path, help="run, start: the dataset folder")
    parser.add_argument("--work", type=Path, help="run: the run folders (outside the work tree)")
    parser.add_argument("--records", type=Path, default=RECORDS, help="the runs' records (default: %(default)s)")
    parser.add_argument("--networks", nargs="+", choices=NETWORKS, default=list(NETWORKS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side, one thread each")
    parser.add_argument("--latency", action="store_true",
                        help="table: first export and time each network (quiet cores), into RECORDS/latency.json")
    parser.add_argument("-o", "--out", type=Path, help="write the table here (default: print it)")
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.step == "run":
        if args.data is None or args.work is None:
            parser.error("run needs --data and --work")
        args.work.mkdir(parents=True, exist_ok=True)
        todo = [(n, s) for s in args.seeds for n in args.networks]   # every network's first seed first
        with ThreadPoolExecutor(args.jobs) as pool:
            for done in [pool.submit(train_and_evaluate, args.data, args.work, args.records, n, s, 1) for n, s in todo]:
                done.result()
        return
    if args.step == "start":
        if args.data is None:
            parser.error("start needs --data")
        print(starting_points(args.data, args.records, tuple(args.networks), args.seeds))
        return
    if args.step == "page":
        from rtd_edge.files.outputs import write_text_atomic

        write_text_atomic(PAGE, refresh_page(PAGE.read_text(), args.data))
        print(f"{PAGE}: generated blocks refreshed")
        return
    if args.latency:
        measure_latency(tuple(args.networks), args.records / LATENCY)
    text = table(args.records, tuple(args.networks), args.seeds)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
