"""Decoder: from 8x8 back to full resolution, one Conv-Attention block per scale.

Each stage embeds its input map (the upsampled previous stage, the fused map of its scale
and, at 8x8 and 32x32, the correlation) into tokens with a 1x1 conv + LayerNorm, runs one
Conv-Attention block without CLS token, and is upsampled bilinearly (align_corners=True).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtd_edge.model.config import DETAIL_STRIDE, RTDConfig
from rtd_edge.network.attention import ConvAttentionBlock, ConvPosEnc, ConvRelPosEnc, PatchEmbed, tokens_to_map
from rtd_edge.network.fusion import FusedMaps, fused_channels


def upsample(x: torch.Tensor, factor: int) -> torch.Tensor:
    if factor == 1:   # no Resize node in the graph
        return x
    return F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=True)


def interpolation_matrix(size: int, factor: int, device=None) -> torch.Tensor:
    """[size * factor, size]: each output row's bilinear weights on the input rows (align_corners=True).

    Built with tensor ops from aranges, as the correlation's index is: the graph carries no table.
    """
    out = size * factor
    src = torch.arange(out, device=device, dtype=torch.float32) * ((size - 1) / (out - 1))
    low = src.floor().clamp(max=size - 2)          # the last row lies on the last input row: all weight on low + 1
    frac = src - low
    rows = torch.arange(size, device=device, dtype=torch.float32)[None, :]
    return (1 - frac)[:, None] * (rows == low[:, None]) + frac[:, None] * (rows == low[:, None] + 1)


def upsample_by_products(x: torch.Tensor, factor: int) -> torch.Tensor:
    """``upsample`` as two matrix products (rows, then columns): the same bilinear values within float
    rounding. For a map of few channels (the logits) far cheaper in OpenVINO than its Interpolate,
    whose cost follows the output's pixels, not its channels (model_card/history.md: the head at the detail scale)."""
    height, width = x.shape[-2:]
    if factor == 1 or min(height, width) < 2:
        return upsample(x, factor)
    return interpolation_matrix(height, factor, x.device) @ x @ interpolation_matrix(width, factor, x.device).T


class DecoderStage(nn.Module):
    def __init__(self, in_chans: int, dim: int, mlp_ratio: int, cfg: RTDConfig):
        super().__init__()
        self.patch_embed = PatchEmbed(in_chans, dim, 1, cfg.patch_norm_eps)
        cpe = ConvPosEnc(dim, 3, num_prefix_tokens=0)
        crpe = ConvRelPosEnc(dim // cfg.num_heads, cfg.crpe_window, num_prefix_tokens=0)
        self.block = ConvAttentionBlock(dim, cfg.num_heads, mlp_ratio, cpe, crpe, cfg.block_norm_eps, cfg.drop_rate)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens, size = self.patch_embed(x)               # [B, H*W, dim]
        return tokens_to_map(self.block(tokens, size), size)


class DetailRefine(nn.Module):
    """The decoder's output at the detail maps' scale plus a correction from both lanes' detail maps
    and their difference: t + conv3x3(relu(bn(conv1x1(cat(t, d_goal, d_cur, |d_goal - d_cur|))))).

    Its last conv starts at zero (``init_weights``), so a network warm-started without it begins
    with nearly the outputs it had (only the upsampling, now by way of stride 4, differs).
    """

    def __init__(self, dim: int, detail_dim: int):
        super().__init__()
        hidden = 2 * dim
        self.mix = nn.Sequential(nn.Conv2d(dim + 3 * detail_dim, hidden, 1, bias=False),
                                 nn.BatchNorm2d(hidden), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(hidden, dim, 3, 1, 1)

    def forward(self, t: torch.Tensor, goal: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        return t + self.out(self.mix(torch.cat([t, goal, current, (goal - current).abs()], dim=1)))


class Decoder(nn.Module):
    def __init__(self, cfg: RTDConfig):
        super().__init__()
        c1, c2, c3, c4 = fused_channels(cfg)
        d, r, corr = cfg.decoder_dims, cfg.decoder_mlp_ratios, cfg.corr_channels
        self.refine = DetailRefine(d[3], cfg.detail_dim) if cfg.detail_dim else None
        self.detail_upsample = cfg.patch_size // DETAIL_STRIDE     # stage 1's scale -> the detail maps'
        # the last upsampling, to the head's scale: from stage 1's (no detail path) or the detail maps'
        self.final_upsample = (DETAIL_STRIDE if cfg.detail_dim else cfg.patch_size) // cfg.head_stride
        self.stage4 = DecoderStage(cfg.bottleneck_dim + c4 + corr, d[0], r[0], cfg)   # 8x8
        self.stage3 = DecoderStage(d[0] + c3, d[1], r[1], cfg)                        # 16x16
        self.stage2 = DecoderStage(d[1] + c2 + corr, d[2], r[2], cfg)                 # 32x32
        self.stage1 = DecoderStage(d[2] + c1, d[3], r[3], cfg)                        # 64x64

    def forward(self, fused: FusedMaps, corr4: torch.Tensor, corr2: torch.Tensor,
                detail: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        t = self.stage4(torch.cat([fused.z, fused.x4, corr4], dim=1))
        t = self.stage3(torch.cat([upsample(t, 2), fused.x3], dim=1))
        t = self.stage2(torch.cat([upsample(t, 2), fused.x2, corr2], dim=1))
        t = self.stage1(torch.cat([upsample(t, 2), fused.x1], dim=1))
        if self.refine is not None:
            t = self.refine(upsample(t, self.detail_upsample), *detail)   # [B, 32, H/4, W/4]
        return upsample(t, self.final_upsample)          # [B, 32, H, W] (head_stride 1)
