"""Exact rewrites of a trained network for inference: the same outputs from a cheaper graph.

Each pass is checked end to end by the export's verification against the untouched network.
"""

from __future__ import annotations

import copy

from rtd_edge.model.attention import ConvRelPosEnc
from rtd_edge.model.rtd import RTDNet


def for_inference(model: RTDNet) -> RTDNet:
    """A copy of ``model`` in eval mode with every crpe's windows merged into one conv."""
    fused = copy.deepcopy(model).eval()
    for module in fused.modules():
        # A stage's blocks share one crpe: merge each instance once.
        if isinstance(module, ConvRelPosEnc) and len(module.conv_list) > 1:
            module.merge_windows()
    return fused
