"""FlowNet-style correlation (kernel 1) between the goal and current maps, in plain PyTorch.

out[(j+R)*D + (i+R), y, x] = (1/C) * sum_c a[c, y, x] * b[c, y + s*j, x + s*i], b zero outside,
for j, i in -R..R with R = max_displacement // stride and D = 2R + 1 (441 channels by default).

Computed as one matrix product of every goal position with every current position, then a
fixed gather of the D*D displacements of each position (a zero column stands in for those
that leave the map). No loop over displacements, no custom op: it exports to ONNX as
MatMul + GatherElements. That product grows with the square of the positions: maps of more than
GRAM_MAX_POSITIONS (CSCDNet's f1, 128x128 at 256x256) take one displacement at a time instead
(a product with the shifted map and a mean over channels, D*D times: the same sums in another order).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Maps of more positions than this correlate by shifts: the matrix product's [H*W, H*W] would pass
# 64 MB a sample (64x64 maps).
GRAM_MAX_POSITIONS = 64 * 64


def displacement_index(height: int, width: int, radius: int, stride: int, device=None) -> torch.Tensor:
    """[H*W, D*D] column of the Gram matrix for each position and displacement; H*W = outside.

    Built with tensor ops from aranges, not stored: an exported graph then carries a few
    small constants instead of a 3.6 MB index table (ONNX Runtime folds it once at load).
    """
    steps = torch.arange(-radius, radius + 1, device=device) * stride
    y = torch.arange(height, device=device).repeat_interleave(width)            # [H*W]
    x = torch.arange(width, device=device).repeat(height)
    ty = y[:, None] + steps.repeat_interleave(2 * radius + 1)[None, :]           # [H*W, D*D], j rows
    tx = x[:, None] + steps.repeat(2 * radius + 1)[None, :]                      # i columns
    inside = (ty >= 0) & (ty < height) & (tx >= 0) & (tx < width)
    return torch.where(inside, ty * width + tx, torch.full_like(ty, height * width))


class Correlation(nn.Module):
    """Correlation of two [B, C, H, W] maps -> [B, D*D, H, W], followed by LeakyReLU."""

    def __init__(self, max_displacement: int = 20, stride: int = 2, negative_slope: float = 0.1):
        super().__init__()
        self.radius = max_displacement // stride
        self.stride = stride
        self.negative_slope = negative_slope

    def forward(self, goal: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        B, C, H, W = goal.shape
        if H * W > GRAM_MAX_POSITIONS:
            return F.leaky_relu(self.by_shifts(goal, current), self.negative_slope)
        # 1/C on the goal's [B, C, H*W] rather than on the product's [B, H*W, H*W]: a fraction of the work
        gram = (goal / C).flatten(2).transpose(1, 2) @ current.flatten(2)   # [B, H*W, H*W]
        gram = F.pad(gram, (0, 1))                                        # [B, H*W, H*W + 1]
        index = displacement_index(H, W, self.radius, self.stride, gram.device)
        out = gram.gather(2, index.expand(B, -1, -1))                     # [B, H*W, D*D]
        out = out.transpose(1, 2).reshape(B, -1, H, W)                    # [B, D*D, H, W]
        return F.leaky_relu(out, self.negative_slope)

    def by_shifts(self, goal: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        """The correlation before its activation, one displacement at a time: [B, D*D, H, W]."""
        _, _, H, W = goal.shape
        reach = self.radius * self.stride
        padded = F.pad(current, (reach, reach, reach, reach))             # b zero outside
        steps = range(0, 2 * reach + 1, self.stride)                       # j, then i: -R..R
        return torch.stack([(goal * padded[:, :, y:y + H, x:x + W]).mean(1) for y in steps for x in steps], 1)
