"""``fuse``: exact rewrites of a trained network for inference, the same outputs from a cheaper graph;
``unfuse``: their inverse, the network as trained from its fused copy (a bundle's weights are the
fused network's: rtd_edge/network/weight_map.py).

Each pass is checked end to end by the export's verification against the untouched network.
"""

from __future__ import annotations

import copy

from rtd_edge.network.attention import ConvRelPosEnc, FactorAttnConvRelPosEnc
from rtd_edge.network.rtd import RTDNet


# Attention of at most this many channels computes its heads in one product (merge_heads): in
# the narrow stages the maps are large and the channels few, so the head split and merge cost
# more than the extra multiply-adds of the [C, C] products; in the wide stages it is the other
# way round. The limit that was fastest: benchmarks/results.md, "Inference graph rewrites".
MERGE_HEADS_MAX_DIM = 128


def fuse(model: RTDNet) -> RTDNet:
    """The fused copy of ``model``, in eval mode: every crpe's windows merged into one conv, q, k
    and v as three Linear layers, and the attention heads of the narrow stages in one product."""
    fused = copy.deepcopy(model).eval()
    for module in list(fused.modules()):   # a list: split_qkv replaces submodules as we go
        # A stage's blocks share one crpe: merge each instance once.
        if isinstance(module, ConvRelPosEnc) and len(module.conv_list) > 1:
            module.merge_windows()
        if isinstance(module, FactorAttnConvRelPosEnc):
            module.split_qkv()
            if module.proj.in_features <= MERGE_HEADS_MAX_DIM:
                module.merge_heads()
    return fused


def unfuse(fused: RTDNet) -> RTDNet:
    """The network as trained, from ``fused``: each rewrite of ``fuse`` undone, the weights copied exactly."""
    plain = copy.deepcopy(fused).eval()
    for module in list(plain.modules()):
        if isinstance(module, ConvRelPosEnc) and len(module.splits) < len(module.window_splits):
            module.split_windows()
        if isinstance(module, FactorAttnConvRelPosEnc) and module.qkv_split is not None:
            module.join_qkv()
            module.heads_merged = False
    return plain
