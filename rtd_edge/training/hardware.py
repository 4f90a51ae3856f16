"""Where a run computes: its processes (from torchrun's environment), its device, and whether
bfloat16 autocast pays there."""

from __future__ import annotations

import contextlib
import os

import torch
import torch.distributed as dist

from rtd_edge.training.settings import TrainSettings


class Distributed:
    """Rank and world size, from torchrun's environment (one process when it is absent)."""

    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def broadcast_flag(self, flag: bool) -> bool:
        if self.world == 1:
            return flag
        t = self._flag_tensor(flag)
        dist.broadcast(t, 0)
        return bool(t.item())

    def any_flag(self, flag: bool) -> bool:
        """True on every process when ``flag`` is true on any, so that all of them stop together."""
        if self.world == 1:
            return flag
        t = self._flag_tensor(flag)
        dist.all_reduce(t, dist.ReduceOp.MAX)
        return bool(t.item())

    def _flag_tensor(self, flag: bool) -> torch.Tensor:
        return torch.tensor([int(flag)], device=device_for(self))   # nccl takes GPU tensors only

    def close(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def device_for(d: Distributed) -> torch.device:
    return torch.device(f"cuda:{d.local_rank}") if torch.cuda.is_available() else torch.device("cpu")


def autocast(device: torch.device, bf16: bool):
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def use_bf16(s: TrainSettings, device: torch.device) -> bool:
    """bfloat16 autocast where the hardware computes it: a GPU, or a CPU with AMX or AVX512-BF16.
    Elsewhere oneDNN emulates it, slower than float32 itself (benchmarks/train_speed.md)."""
    if not s.bf16:
        return False
    return device.type == "cuda" or (torch.backends.mkldnn.is_available() and cpu_has_bf16())


def cpu_has_bf16() -> bool:
    cpu = torch.cpu
    checks = [getattr(cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(check() for check in checks if check is not None)
