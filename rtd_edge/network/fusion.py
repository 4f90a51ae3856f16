"""Cross-Attentional Encoder: fuses the two lanes' maps scale by scale into x1..x4 and z.

    x1 = cat(h1_goal, h1_cur)                                   128 ch @ 64x64
    x2 = cat(down1(x1), h2_goal, h2_cur)                        320 ch @ 32x32
    x3 = cat(down2(x2), cross_attn(h3_cur -> h3_goal), h3_goal, h3_cur)   1088 ch @ 16x16
    x4 = cat(down3(x3), h4_goal, h4_cur)                        1344 ch @ 8x8
    z  = bottleneck(x4)                                         512 ch @ 8x8
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from rtd_edge.model.config import RTDConfig
from rtd_edge.network.attention import map_to_tokens, tokens_to_map

FUSIONS = ("cross", "none", "cross+self")


class MultiHeadAttention(nn.Module):
    """Attention without q/k/v projections: softmax(q k^T / sqrt(Ch)) v, heads merged, then proj.

    Dropout on the attention weights and after the projection, as the authors' transformer.py.

    Queries come from the current image, keys and values from the goal: each current position
    looks up what the goal had, so an unmatched position (a rearranged object) stands out.
    """

    def __init__(self, dim: int, num_heads: int, drop: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.proj = nn.Linear(dim, dim)
        self.attn_drop = nn.Dropout(drop)
        self.proj_drop = nn.Dropout(drop)

    def split_heads(self, feat: torch.Tensor) -> torch.Tensor:
        tokens = map_to_tokens(feat)                                   # [B, N, C]
        B, N, C = tokens.shape
        return tokens.reshape(B, N, self.num_heads, C // self.num_heads).transpose(1, 2)  # [B, h, N, Ch]

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        B, C, H, W = query.shape
        q, k, v = self.split_heads(query), self.split_heads(key), self.split_heads(value)
        attn = self.attn_drop(((q * self.scale) @ k.transpose(2, 3)).softmax(dim=-1))   # [B, h, N, N]
        x = (attn @ v).transpose(1, 2).reshape(B, H * W, C)                         # [B, N, C]
        return tokens_to_map(self.proj_drop(self.proj(x)), (H, W))


class Downsample(nn.Module):
    """A 1x1 conv that mixes channels, then a 2x2 stride-2 conv that halves the map."""

    def __init__(self, in_chans: int, out_chans: int):
        super().__init__()
        self.mix = nn.Conv2d(in_chans, out_chans, 1)
        self.down = nn.Conv2d(out_chans, out_chans, 2, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down(self.mix(x))


@dataclass
class FusedMaps:
    x1: torch.Tensor
    x2: torch.Tensor
    x3: torch.Tensor
    x4: torch.Tensor
    z: torch.Tensor


def fused_channels(cfg: RTDConfig) -> tuple[int, int, int, int]:
    """Channels of x1..x4 for a config."""
    e, f = cfg.embed_dims, cfg.fusion_dims
    attended = e[2] if cfg.fusion != "none" else 0
    return 2 * e[0], f[0] + 2 * e[1], f[1] + attended + 2 * e[2], f[2] + 2 * e[3]


class CrossAttentionalEncoder(nn.Module):
    def __init__(self, cfg: RTDConfig):
        super().__init__()
        if cfg.fusion not in FUSIONS:
            raise ValueError(f"unknown fusion {cfg.fusion!r}; choose from {', '.join(FUSIONS)}")
        c1, c2, c3, c4 = fused_channels(cfg)
        f = cfg.fusion_dims
        self.down1 = Downsample(c1, f[0])
        self.down2 = Downsample(c2, f[1])
        self.down3 = Downsample(c3, f[2])
        self.bottleneck = nn.Conv2d(c4, cfg.bottleneck_dim, 1)
        self.cross_attention = (
            MultiHeadAttention(cfg.embed_dims[2], cfg.num_heads, cfg.drop_rate) if cfg.fusion != "none" else None
        )
        self.self_attention = (
            MultiHeadAttention(cfg.embed_dims[2], cfg.num_heads, cfg.drop_rate) if cfg.fusion == "cross+self" else None
        )

    def attend(self, goal3: torch.Tensor, current3: torch.Tensor) -> list[torch.Tensor]:
        if self.cross_attention is None:
            return []
        a3 = self.cross_attention(query=current3, key=goal3, value=goal3)
        if self.self_attention is not None:
            a3 = self.self_attention(a3, a3, a3)
        return [a3]

    def forward(self, goal: list[torch.Tensor], current: list[torch.Tensor]) -> FusedMaps:
        g1, g2, g3, g4 = goal
        c1, c2, c3, c4 = current
        x1 = torch.cat([g1, c1], dim=1)
        x2 = torch.cat([self.down1(x1), g2, c2], dim=1)
        x3 = torch.cat([self.down2(x2), *self.attend(g3, c3), g3, c3], dim=1)
        x4 = torch.cat([self.down3(x3), g4, c4], dim=1)
        return FusedMaps(x1, x2, x3, x4, self.bottleneck(x4))
