"""Training speed: milliseconds per training sample of the step ``rtd-edge train`` runs.

    python -m rtd_edge.benchmarks.train_speed [--sizes 256 128] [--threads 2] [--json FILE]

Each configuration builds its model and optimizer with the training code's own functions
(``build_model``, ``build_optimizer``) and times ``training_step`` (forward under the same
bfloat16 autocast, CE + Dice loss, backward, Adam step) on a synthetic batch. The
configurations are timed in turns, a block of steps each, so that a machine whose speed drifts
slows all of them alike; the figure is the median block. Rows:

* ``baseline``: the paper recipe with the depthwise convolutions in bfloat16 under autocast and
  glibc's heap returning freed memory, which is what the code did before ``DepthwiseConv2d``
  and ``keep_freed_memory`` (the reference point for ratios);
* ``cpu-returned``: the small-budget recipe with freed memory returned, as before ``keep_freed_memory``;
* ``paper``: the paper recipe as trained now (depthwise convolutions in float32, freed memory kept);
* ``cpu``: the small-budget recipe (no dropout), as trained now.

The older behaviours are replayed by this module, not kept in the training code:
``plain_autocast_depthwise`` (the depthwise convs under plain autocast) and
``return_freed_memory`` (glibc's heap rule).

The heap's behaviour is the process's, so it is set before each block, and a block that follows
one of the other behaviour starts with an untimed step (its first step re-grows or trims the heap).

Beside them it prints each size's floor: the step's matrix-product and convolution FLOPs
(three times the forward's, from PyTorch's FLOP counter) at this machine's dense matrix-product rate in
the step's precision, measured in the same run. No step of this network trains faster than its
floor on the machine that printed it.

Figures and their history: benchmarks/train_speed.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch import nn
from tqdm import tqdm

from rtd_edge.network.complexity import count_macs
from rtd_edge.training.memory import M_MMAP_MAX, M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, _apply, keep_freed_memory
from rtd_edge.network.attention import DepthwiseConv2d
from rtd_edge.training.hardware import use_bf16
from rtd_edge.training.loop import build_model, build_optimizer, training_step
from rtd_edge.training.settings import TrainSettings

# Where glibc's own dynamic rule settles under a training step: each freed mmapped chunk raises
# the mmap threshold to its size up to 32 MiB, and the trim threshold to twice that, so every
# tensor above 32 MiB is mmapped and unmapped (the behaviour before ``keep_freed_memory``).
GLIBC_STEADY = {M_MMAP_MAX: 65536, M_MMAP_THRESHOLD: 32 * 2**20, M_TRIM_THRESHOLD: 64 * 2**20}


def return_freed_memory() -> bool:
    """glibc's own behaviour under training, back (the rows that time the code before
    ``keep_freed_memory``, and the end of a measurement). False where this is not glibc."""
    return _apply(GLIBC_STEADY)


class AutocastDepthwiseConv2d(DepthwiseConv2d):
    """A depthwise conv under plain autocast, bfloat16 in training: the baseline's, as the code
    ran before ``DepthwiseConv2d`` kept these convs in float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.Conv2d.forward(self, x)


def plain_autocast_depthwise(model: nn.Module) -> nn.Module:
    """``model`` (changed in place) with each ``DepthwiseConv2d`` under plain autocast."""
    for m in model.modules():
        if type(m) is DepthwiseConv2d:
            m.__class__ = AutocastDepthwiseConv2d
    return model


# name: (recipe, depthwise convs in float32 under autocast, freed memory kept in the heap)
CONFIGURATIONS = {
    "baseline": ("paper", False, False),
    "cpu-returned": ("cpu", True, False),     # in this order, the heap changes twice a round
    "paper": ("paper", True, True),
    "cpu": ("cpu", True, True),
}


class Configuration:
    def __init__(self, name: str, size: int, batch: int, seed: int = 0):
        recipe, depthwise_float32, self.keep_heap = CONFIGURATIONS[name]
        self.name, self.size, self.batch = name, size, batch
        settings = TrainSettings(data="", out="", recipe=recipe, size=size, batch_size=batch, seed=seed)
        torch.manual_seed(seed)
        self.model = build_model(settings).train()
        if not depthwise_float32:
            plain_autocast_depthwise(self.model)
        self.optimizer = build_optimizer(self.model, settings)
        self.device = torch.device("cpu")
        self.bf16 = use_bf16(settings, self.device)
        g = torch.Generator().manual_seed(seed)
        self.x = torch.rand(batch, 6, size, size, generator=g) * 2 - 1
        self.y = (torch.rand(batch, size, size, generator=g) < 0.06).long()
        self.blocks_ms: list[float] = []

    def step(self) -> None:
        training_step(self.model, self.optimizer, self.x, self.y, self.device, self.bf16)

    def time_block(self, steps: int) -> None:
        started = time.perf_counter()
        for _ in range(steps):
            self.step()
        self.blocks_ms.append((time.perf_counter() - started) * 1000 / (steps * self.batch))

    def row(self, threads: int, floor: dict) -> dict:
        return {"size": self.size, "batch": self.batch, "threads": threads, "configuration": self.name,
                "recipe": CONFIGURATIONS[self.name][0], "bf16": self.bf16, "heap_kept": self.keep_heap,
                "ms_per_sample": round(statistics.median(self.blocks_ms), 1),
                "blocks_ms_per_sample": [round(b, 1) for b in self.blocks_ms], **floor}


def training_gflop_per_sample(size: int) -> float:
    """Matrix-product and convolution GFLOP of one sample's training step, forward and backward.

    Three times the forward's: the backward computes each product twice more, for the input's
    and the weight's gradient. The backward is not counted by PyTorch's FLOP counter because its
    convolution_backward formula ignores groups (it counts a depthwise conv as a dense one).
    """
    model = build_model(TrainSettings(data="", out="", recipe="cpu", size=size, batch_size=1))
    return 3 * 2 * count_macs(model, (size, size))["total"] / 1e9


def matmul_gflops(dtype: torch.dtype, n: int = 2048, repeats: int = 5) -> float:
    """This machine's dense matrix-product rate (n x n by n x n, median of ``repeats``)."""
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    a @ b                                                             # warm-up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - started)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def floor_of(size: int, bf16: bool) -> dict:
    """The size's floor: its training FLOPs at the matrix-product rate of the step's precision."""
    gflop = training_gflop_per_sample(size)
    rate = matmul_gflops(torch.bfloat16 if bf16 else torch.float32)
    return {"gflop_per_sample": round(gflop, 2), "matmul_gflops": round(rate, 1),
            "floor_ms_per_sample": round(gflop / rate * 1000, 1)}


def measure(sizes, names, batch: int, threads: int, blocks: int, steps: int) -> list[dict]:
    torch.set_num_threads(threads)
    rows = []
    heap_kept = None
    try:
        for size in sizes:
            configs = [Configuration(name, size, batch) for name in names]
            for c in configs:
                c.step()                                              # warm-up: allocations, kernels
            bar = tqdm(total=blocks * len(configs), desc=f"train step {size}x{size}", disable=None, leave=False)
            for _ in range(blocks):
                for c in configs:
                    if c.keep_heap != heap_kept:
                        keep_freed_memory() if c.keep_heap else return_freed_memory()
                        heap_kept = c.keep_heap
                        c.step()                                      # the heap's first step after a change
                    c.time_block(steps)
                    bar.update()
            bar.close()
            floor = floor_of(size, configs[0].bf16)
            rows += [c.row(threads, floor) for c in configs]
            del configs
    finally:
        return_freed_memory()                                         # the process's heap as glibc runs it
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| size | configuration | ms per sample (median) | vs baseline | floor (ms) | vs floor |",
             "|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        base = next((b for b in rows if b["size"] == r["size"] and b["configuration"] == "baseline"), None)
        ratio = f"{base['ms_per_sample'] / r['ms_per_sample']:.2f}x faster" if base else ""
        lines.append(f"| {r['size']} | {r['configuration']} | {r['ms_per_sample']:.1f} | {ratio} "
                     f"| {r['floor_ms_per_sample']:.1f} | {r['ms_per_sample'] / r['floor_ms_per_sample']:.2f}x |")
    for r in {r["size"]: r for r in rows}.values():
        precision = "bfloat16" if r["bf16"] else "float32"
        lines.append(f"floor at {r['size']}: {r['gflop_per_sample']:.2f} GFLOP per sample (matrix products and "
                     f"convolutions, forward and backward) at {r['matmul_gflops']:.1f} GFLOPS "
                     f"({precision} matrix products on {r['threads']} threads, this run)")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtd_edge.benchmarks.train_speed", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[256, 128], help="square training sizes")
    p.add_argument("--configurations", nargs="+", choices=list(CONFIGURATIONS), default=list(CONFIGURATIONS))
    p.add_argument("--batch", type=int, default=16, help="training batch")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--blocks", type=int, default=3, help="timed blocks per configuration (in turns)")
    p.add_argument("--steps", type=int, default=2, help="training steps per block")
    p.add_argument("--json", help="write {'results': [...]} to this file")
    args = p.parse_args(argv)
    for name in ("batch", "threads", "blocks", "steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1")
    if any(size < 32 or size % 32 for size in args.sizes):
        p.error("--sizes must be multiples of 32")
    rows = measure(args.sizes, args.configurations, args.batch, args.threads, args.blocks, args.steps)
    print(table(rows))
    if args.json:
        from rtd_edge.files.outputs import write_text_atomic

        write_text_atomic(args.json, json.dumps({"results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
