"""Serial Encoder: one lane per image, four stages, each a patch embedding plus blocks.

A lane maps a [B, 3, 256, 256] image to the multi-scale maps
h1 [B, 64, 64, 64], h2 [B, 128, 32, 32], h3 [B, 320, 16, 16], h4 [B, 512, 8, 8],
and, where the config has a detail path, d [B, detail_dim, 64, 64] from a small conv stem.
"""

from __future__ import annotations

import torch
from torch import nn

from rtd_edge.model.config import RTDConfig
from rtd_edge.network.attention import (
    ConvAttentionBlock, ConvPosEnc, ConvRelPosEnc, PatchEmbed, tokens_to_map,
)


class SerialStage(nn.Module):
    """Patch embedding, a learned CLS token, then CoaT serial blocks sharing one cpe and crpe."""

    def __init__(self, in_chans: int, dim: int, patch: int, depth: int, mlp_ratio: int, cfg: RTDConfig):
        super().__init__()
        self.patch_embed = PatchEmbed(in_chans, dim, patch, cfg.patch_norm_eps)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        cpe = ConvPosEnc(dim, 3, num_prefix_tokens=1)
        crpe = ConvRelPosEnc(dim // cfg.num_heads, cfg.crpe_window, num_prefix_tokens=1)
        self.blocks = nn.ModuleList(
            ConvAttentionBlock(dim, cfg.num_heads, mlp_ratio, cpe, crpe, cfg.block_norm_eps, cfg.drop_rate)
            for _ in range(depth)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens, size = self.patch_embed(x)               # [B, H*W, C]
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), tokens], dim=1)
        for block in self.blocks:
            x = block(x, size)
        return tokens_to_map(x[:, 1:], size)             # drop CLS -> [B, C, H, W]


class ResidualBlock(nn.Module):
    """ResNet basic block (ablation i: convolutions instead of serial blocks)."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(dim, dim, 3, 1, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(dim)
        self.conv2 = nn.Conv2d(dim, dim, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(dim)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.bn1(self.conv1(x)))
        return self.act(x + self.bn2(self.conv2(y)))


class ResidualStage(nn.Module):
    """The same patch embedding as a serial stage, followed by residual blocks."""

    def __init__(self, in_chans: int, dim: int, patch: int, depth: int, mlp_ratio: int, cfg: RTDConfig):
        super().__init__()
        self.patch_embed = PatchEmbed(in_chans, dim, patch, cfg.patch_norm_eps)
        self.blocks = nn.Sequential(*(ResidualBlock(dim) for _ in range(depth)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens, size = self.patch_embed(x)
        return self.blocks(tokens_to_map(tokens, size))


class DetailStem(nn.Module):
    """Two 3x3 stride-2 convs, then ``depth`` 3x3 convs at stride 4, each with BatchNorm and ReLU:
    [B, 3, H, W] -> [B, D, H/4, W/4].

    Cheap local features at a finer grid than the first patch embedding's (8x8 pixels in the
    small network), where an object a few pixels wide is still its own cell.
    """

    def __init__(self, in_chans: int, dim: int, depth: int = 0):
        super().__init__()
        mid = (dim + 1) // 2
        self.layers = nn.Sequential(
            nn.Conv2d(in_chans, mid, 3, 2, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, dim, 3, 2, 1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True),
            *(layer for _ in range(depth)
              for layer in (nn.Conv2d(dim, dim, 3, 1, 1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True))),
        )

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.layers(image)


STAGES = {"serial": SerialStage, "residual": ResidualStage}


class SerialEncoder(nn.Module):
    """One lane: four stages at strides 4, 8, 16, 32."""

    def __init__(self, cfg: RTDConfig):
        super().__init__()
        if cfg.encoder_block not in STAGES:
            raise ValueError(f"unknown encoder_block {cfg.encoder_block!r}; choose from {', '.join(STAGES)}")
        stage = STAGES[cfg.encoder_block]
        in_dims = (cfg.in_chans, *cfg.embed_dims[:-1])
        patches = (cfg.patch_size,) + (2,) * (len(cfg.embed_dims) - 1)
        self.stages = nn.ModuleList(
            stage(i, d, p, depth, r, cfg)
            for i, d, p, depth, r in zip(in_dims, cfg.embed_dims, patches, cfg.serial_depths, cfg.mlp_ratios)
        )
        self.detail = DetailStem(cfg.in_chans, cfg.detail_dim, cfg.detail_depth) if cfg.detail_dim else None

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        maps = []
        x = image
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        if self.detail is not None:
            maps.append(self.detail(image))
        return maps                                      # [h1, h2, h3, h4] (+ [d])
