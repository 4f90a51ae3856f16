"""Counting what a forward pass costs: parameters and multiply-adds, measured, not quoted."""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode


def count_parameters(model: nn.Module) -> int:
    """Distinct parameter tensors (the shared cpe/crpe modules count once)."""
    return sum(p.numel() for p in model.parameters())


def count_macs(model: nn.Module, input_size: tuple[int, int]) -> dict[str, int]:
    """Multiply-adds of one goal/current pair, by operator, from PyTorch's FLOP counter.

    The counter sees every matrix product and convolution that runs (attention products and
    the correlation's Gram matrix included); FLOPs are 2 per multiply-add.
    """
    x = torch.zeros(1, 2 * model.cfg.in_chans, *input_size)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(x)
    per_op = {str(op).split(".")[-1]: n // 2 for op, n in counter.get_flop_counts()["Global"].items()}
    return {"total": sum(per_op.values()), **per_op}
