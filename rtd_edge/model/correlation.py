"""FlowNet-style correlation (kernel 1) between the goal and current maps, in plain PyTorch.

out[(j+R)*D + (i+R), y, x] = (1/C) * sum_c a[c, y, x] * b[c, y + s*j, x + s*i], b zero outside,
for j, i in -R..R with R = max_displacement // stride and D = 2R + 1 (441 channels by default).

Computed as one matrix product of every goal position with every current position, then a
fixed gather of the D*D displacements of each position (a zero column stands in for those
that leave the map). No loop over displacements, no custom op: it exports to ONNX as
MatMul + GatherElements.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@functools.lru_cache(maxsize=16)
def displacement_index(height: int, width: int, radius: int, stride: int) -> torch.Tensor:
    """[H*W, D*D] column of the Gram matrix for each position and displacement; H*W = outside.

    Built in NumPy so that an exported graph holds it as one constant, not as the ops that made it.
    """
    steps = np.arange(-radius, radius + 1) * stride
    dy, dx = np.meshgrid(steps, steps, indexing="ij")                  # [D, D], j rows, i columns
    y, x = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    ty = y.reshape(-1, 1) + dy.reshape(1, -1)                           # [H*W, D*D]
    tx = x.reshape(-1, 1) + dx.reshape(1, -1)
    inside = (ty >= 0) & (ty < height) & (tx >= 0) & (tx < width)
    return torch.from_numpy(np.where(inside, ty * width + tx, height * width).astype(np.int64))


class Correlation(nn.Module):
    """Correlation of two [B, C, H, W] maps -> [B, D*D, H, W], followed by LeakyReLU."""

    def __init__(self, max_displacement: int = 20, stride: int = 2, negative_slope: float = 0.1):
        super().__init__()
        self.radius = max_displacement // stride
        self.stride = stride
        self.negative_slope = negative_slope

    def forward(self, goal: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        B, C, H, W = goal.shape
        gram = goal.flatten(2).transpose(1, 2) @ current.flatten(2) / C   # [B, H*W, H*W]
        gram = F.pad(gram, (0, 1))                                        # [B, H*W, H*W + 1]
        index = displacement_index(H, W, self.radius, self.stride).to(gram.device)
        out = gram.gather(2, index.expand(B, -1, -1))                     # [B, H*W, D*D]
        out = out.transpose(1, 2).reshape(B, -1, H, W)                    # [B, D*D, H, W]
        return F.leaky_relu(out, self.negative_slope)
