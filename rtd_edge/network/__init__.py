"""The networks, one module per part of the paper's figure: RTDNet (the paper's, its ablations and the edge
network), and CSCDNet (its comparison). ``build_network`` makes the one a config describes."""

from rtd_edge.config import RTDConfig
from rtd_edge.network.cscdnet import CSCDNet
from rtd_edge.network.rtd import RTDNet

__all__ = ["CSCDNet", "Network", "RTDNet", "build_network"]

Network = RTDNet | CSCDNet


def build_network(cfg: RTDConfig) -> Network:
    return CSCDNet(cfg) if cfg.architecture == "cscdnet" else RTDNet(cfg)
