"""The network, one module per part of the paper's figure."""

from rtd_edge.model.rtd import RTDNet

__all__ = ["RTDNet"]
