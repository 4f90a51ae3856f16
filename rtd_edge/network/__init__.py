"""The networks, one module per part of the paper's figure: RTDNet (the paper's, its ablations and the edge
network), and CSCDNet (its comparison). ``build_network`` makes the one a config describes."""

import torch

from rtd_edge.config import RTDConfig
from rtd_edge.network.cscdnet import CSCDNet
from rtd_edge.network.rtd import RTDNet

__all__ = ["CSCDNet", "Network", "RTDNet", "build_network", "settle_batch_norms"]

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
