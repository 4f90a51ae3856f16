"""The Co-Scale Cross-Attentional Transformer for rearrangement target detection, top to bottom.

    goal [B,3,H,W] --SerialEncoder(goal lane)----> h1..h4 (goal) --+--> Correlation(h4), Correlation(h2)
    cur  [B,3,H,W] --SerialEncoder(current lane)-> h1..h4 (cur) ---+--> CrossAttentionalEncoder -> x1..x4, z
                                                       Decoder(z, x*, correlations) -> [B,32,H,W]
                                                       (+ DetailRefine at H/4 from both lanes' detail maps)
                                                       SegmentationHead -> logits [B,2,H,W]
                                                       (or at H/head_stride, the logits upsampled)
"""

from __future__ import annotations

import torch
from torch import nn

from rtd_edge.model.config import RTDConfig
from rtd_edge.network.correlation import Correlation
from rtd_edge.network.decoder import Decoder, DetailRefine, upsample_by_products
from rtd_edge.network.encoder import SerialEncoder
from rtd_edge.network.fusion import CrossAttentionalEncoder


class SegmentationHead(nn.Module):
    """BatchNorm -> ReLU -> 1x1 conv to the class logits."""

    def __init__(self, dim: int, num_classes: int):
        super().__init__()
        self.norm = nn.BatchNorm2d(dim)
        self.act = nn.ReLU(inplace=True)
        self.classifier = nn.Conv2d(dim, num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.act(self.norm(x)))


class RTDNet(nn.Module):
    def __init__(self, cfg: RTDConfig = RTDConfig()):
        super().__init__()
        if cfg.architecture != "rtd":
            raise ValueError(f"a {cfg.architecture} config is no RTDNet's (rtd_edge.network.build_network)")
        self.cfg = cfg
        self.encoder_goal = SerialEncoder(cfg)
        self.encoder_current = SerialEncoder(cfg)
        self.correlation = Correlation(cfg.corr_max_displacement, cfg.corr_stride, cfg.corr_negative_slope)
        self.fusion = CrossAttentionalEncoder(cfg)
        self.decoder = Decoder(cfg)
        self.head = SegmentationHead(cfg.decoder_dims[-1], cfg.num_classes)
        init_weights(self)

    @property
    def classifier(self) -> nn.Conv2d:
        """The last layer: a 1x1 conv to the class logits."""
        return self.head.classifier

    def encode_goal(self, goal: torch.Tensor) -> list[torch.Tensor]:
        """The goal lane alone: a robot that knows its goal view can compute this once."""
        return self.encoder_goal(goal)

    def from_goal_maps(self, goal_maps: list[torch.Tensor], current: torch.Tensor) -> torch.Tensor:
        """Logits [B, 2, H, W] from the goal lane's maps and the current image [B, 3, H, W]."""
        cur_maps = self.encoder_current(current)
        corr4 = self.correlation(goal_maps[3], cur_maps[3])   # [B, 441, 8, 8]
        corr2 = self.correlation(goal_maps[1], cur_maps[1])   # [B, 441, 32, 32]
        fused = self.fusion(goal_maps[:4], cur_maps[:4])
        detail = (goal_maps[4], cur_maps[4]) if self.cfg.detail_dim else None
        return upsample_by_products(self.head(self.decoder(fused, corr4, corr2, detail)), self.cfg.head_stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, 6, H, W]: goal channels first, then current (BGR, /128 - 1) -> logits [B, 2, H, W]."""
        c = self.cfg.in_chans
        return self.from_goal_maps(self.encode_goal(x[:, :c]), x[:, c:])


def init_weights(model: nn.Module) -> None:
    """The reference's init: Linear trunc-normal(0.02), norms 1/0, convs Xavier-uniform (ReLU gain)."""
    for m in model.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.LayerNorm, nn.BatchNorm2d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Conv2d):
            nn.init.xavier_uniform_(m.weight, gain=nn.init.calculate_gain("relu"))
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    for name, p in model.named_parameters():
        if name.endswith("cls_token"):
            nn.init.trunc_normal_(p, std=0.02)
    for m in model.modules():
        if isinstance(m, DetailRefine):
            nn.init.zeros_(m.out.weight)
            nn.init.zeros_(m.out.bias)
