"""The networks, one module per part of the paper's figure: RTDNet (the paper's, its ablations and the edge
network), and CSCDNet (its comparison). ``build_network`` makes the one a config describes."""

import math

import torch

from rtd_edge.model.config import RTDConfig
from rtd_edge.network.cscdnet import CSCDNet
from rtd_edge.network.rtd import RTDNet

__all__ = ["CSCDNet", "Network", "RTDNet", "build_network", "settle_batch_norms", "start_at_prior"]

Network = RTDNet | CSCDNet


def build_network(cfg: RTDConfig) -> Network:
    return CSCDNet(cfg) if cfg.architecture == "cscdnet" else RTDNet(cfg)


@torch.no_grad()
def settle_batch_norms(model: Network, batches: int = 3, batch_size: int = 4) -> Network:
    """An untrained network as a trained one stands: each BatchNorm's running statistics the average over a
    few random batches of its inputs, so its logits are of a trained network's size (a few units; at the
    default statistics, thousands), which export's verification tolerance is set for. In eval mode."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for norm in norms:
        norm.momentum = None   # a cumulative average
    model.train()
    for _ in range(batches):
        model(torch.rand(batch_size, 6, *model.cfg.input_size) * 2 - 1)
    for norm in norms:
        norm.momentum = 0.1
    return model.eval()


@torch.no_grad()
def start_at_prior(model: Network, prior: float) -> Network:
    """The classifier of a network trained from scratch started at p(changed) = ``prior`` at every pixel:
    weights N(0, 0.01), bias log(prior / (1 - prior)) on class 1 (RetinaNet's prior init). The reference's
    Xavier init starts each seed at its own random lean to one class, some far to 'changed'
    (benchmarks/table2.md: the start lottery it brings at a small budget)."""
    classifier = model.classifier
    torch.nn.init.normal_(classifier.weight, std=0.01)
    torch.nn.init.zeros_(classifier.bias)
    classifier.bias[1] = math.log(prior / (1 - prior))
    return model
