"""CSCDNet (Sakurada, Shibuya and Wang, ICRA 2020), the paper's main comparison, as its authors built it.

    goal [B,3,H,W] --ResNet-18 lane + conv5, conv6--> f1..f6 (goal)  --+
    cur  [B,3,H,W] --ResNet-18 lane + conv5, conv6--> f1..f6 (cur)   --+--> Decoder -> logits [B,2,H,W]
            f1 [w, H/2]  f2 [w, H/4]  f3 [2w, H/8]  f4 [4w, H/16]  f5 [8w, H/32]  f6 [16w, H/64]

with w = cfg.cscdnet_width, 64 as the authors (ResNet-18's widths; smaller for quick tests).

The decoder runs from both lanes' f6 back up with residual blocks that take both lanes' maps of each
scale as skips, and the correlation of the two lanes (FlowNet style, displacements up to 20 at
stride 2: 441 channels, LeakyReLU 0.1) at f3 and at f1. Layer by layer it follows the authors' code
(kensakurada/sscdnet, cscdnet.py), which starts both lanes from ImageNet ResNet-18 weights; nothing is
downloaded here, so this one starts from scratch as every network of this package does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from rtd_edge.model.config import RTDConfig
from rtd_edge.network.correlation import Correlation
from rtd_edge.network.decoder import upsample   # bilinear, align_corners=True, as the authors' nn.Upsample
from rtd_edge.network.rtd import init_weights


def conv_bn(cin: int, cout: int, kernel: int, stride: int = 1, bias: bool = False) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=bias), nn.BatchNorm2d(cout)]


class ResidualBlock(nn.Module):
    """The authors' ResBL: conv3x3-BN-ReLU, conv3x3(-upsample)-BN, plus a shortcut, then ReLU.

    ``skip_in`` channels join the input of the first conv, ``skip_mid`` those of the second (both
    lanes' maps of the scale); ``doubles``: the output's side twice the input's, the shortcut's too.
    """

    def __init__(self, cin: int, mid: int, cout: int, stride: int = 1, doubles: bool = False,
                 skip_in: int = 0, skip_mid: int = 0):
        super().__init__()
        self.conv1, self.bn1 = conv_bn(cin + skip_in, mid, 3, stride)
        self.conv2, self.bn2 = conv_bn(mid + skip_mid, cout, 3)
        self.factor = 2 if doubles else 1   # of the side, after the second conv and the shortcut's
        # a 1x1 conv (-upsample)-BN shortcut where the block changes the channels or the side
        self.shortcut_conv = self.shortcut_norm = None
        if cin != cout or stride > 1 or doubles:
            self.shortcut_conv = nn.Conv2d(cin, cout, 1, stride, bias=False)
            self.shortcut_norm = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor, skip_in: torch.Tensor | None = None,
                skip_mid: torch.Tensor | None = None) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x if skip_in is None else torch.cat([x, skip_in], 1))))
        y = self.conv2(y if skip_mid is None else torch.cat([y, skip_mid], 1))
        y = self.bn2(upsample(y, self.factor))
        identity = x
        if self.shortcut_conv is not None:
            identity = self.shortcut_conv(x)
            identity = self.shortcut_norm(upsample(identity, self.factor))
        return F.relu(y + identity)


class Lane(nn.Module):
    """One image's encoder: ResNet-18 (stem, four stages of two blocks) and two 16w-channel convs."""

    def __init__(self, in_chans: int, w: int):
        super().__init__()
        self.stem = nn.Sequential(*conv_bn(in_chans, w, 7, 2), nn.ReLU(inplace=True))       # f1, H/2
        self.pool = nn.MaxPool2d(3, 2, 1)
        self.stages = nn.ModuleList(
            nn.Sequential(ResidualBlock(cin, cout, cout, stride), ResidualBlock(cout, cout, cout))
            for cin, cout, stride in ((w, w, 1), (w, 2 * w, 2), (2 * w, 4 * w, 2), (4 * w, 8 * w, 2)))  # f2..f5
        self.top = nn.Sequential(*conv_bn(8 * w, 16 * w, 3, 2, bias=True), nn.ReLU(inplace=True),
                                 *conv_bn(16 * w, 16 * w, 3, 1, bias=True), nn.ReLU(inplace=True))  # f6, H/64

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        maps = [self.stem(image)]
        x = self.pool(maps[0])
        for stage in self.stages:
            x = stage(x)
            maps.append(x)
        maps.append(self.top(x))
        return maps                                        # [f1, ..., f6]


class Decoder(nn.Module):
    """From both lanes' f6 to the logits, the skips and correlations joining scale by scale."""

    def __init__(self, cfg: RTDConfig):
        super().__init__()
        w, corr = cfg.cscdnet_width, cfg.corr_channels
        self.correlation = Correlation(cfg.corr_max_displacement, cfg.corr_stride, cfg.corr_negative_slope)
        self.top = nn.Sequential(*conv_bn(32 * w, 16 * w, 3, bias=True), nn.ReLU(inplace=True),
                                 nn.Conv2d(16 * w, 8 * w, 3, 1, 1))
        self.top_norm = nn.BatchNorm2d(8 * w)                                      # after the upsampling
        self.res5 = ResidualBlock(8 * w, 8 * w, 8 * w, skip_mid=16 * w)             # H/32, skip: f5
        self.res5_up = ResidualBlock(8 * w, 8 * w, 4 * w, doubles=True)
        self.res4 = ResidualBlock(4 * w, 4 * w, 4 * w, skip_mid=8 * w)              # H/16, skip: f4
        self.res4_up = ResidualBlock(4 * w, 4 * w, 2 * w, doubles=True)
        self.res3 = ResidualBlock(2 * w, 2 * w, 2 * w, skip_in=4 * w + corr)        # H/8, skip: f3 + corr
        self.res3_up = ResidualBlock(2 * w, 2 * w, w, doubles=True)
        self.res2 = ResidualBlock(w, w, w, skip_mid=2 * w)                          # H/4, skip: f2
        self.res2_out = ResidualBlock(w, w, w)
        self.fuse1 = nn.Conv2d(3 * w + corr, w, 7, 1, 3, bias=False)                # H/2: f1 + corr
        self.fuse1_norm = nn.BatchNorm2d(w)                                        # after the upsampling
        self.classifier = nn.Conv2d(w, cfg.num_classes, 1)

    def forward(self, goal: list[torch.Tensor], current: list[torch.Tensor]) -> torch.Tensor:
        both = [torch.cat([g, c], 1) for g, c in zip(goal, current)]
        x = F.relu(self.top_norm(upsample(self.top(both[5]), 2)))                  # [B, 8w, H/32]
        x = self.res5_up(self.res5(x, skip_mid=both[4]))                          # [B, 4w, H/16]
        x = self.res4_up(self.res4(x, skip_mid=both[3]))                          # [B, 2w, H/8]
        corr3 = self.correlation(goal[2], current[2])                             # [B, 441, H/8]
        x = self.res3_up(self.res3(x, skip_in=torch.cat([both[2], corr3], 1)))    # [B, w, H/4]
        x = upsample(self.res2_out(self.res2(x, skip_mid=both[1])), 2)              # [B, w, H/2]
        corr1 = self.correlation(goal[0], current[0])                             # [B, 441, H/2]
        x = self.fuse1(torch.cat([x, both[0], corr1], 1))
        return self.classifier(F.relu(self.fuse1_norm(upsample(x, 2))))            # [B, 2, H, W]


class CSCDNet(nn.Module):
    """The two lanes and the decoder, with RTDNet's interface: encode_goal, detect, forward."""

    # Its 1024-channel 3x3 convolutions sum 9,216 products per output: summed in another order (ONNX Runtime's,
    # OpenVINO's), float32's rounding moves its logits by up to about 2e-4, past the paper network's 1e-4.
    export_tolerance = 5e-4

    def __init__(self, cfg: RTDConfig):
        super().__init__()
        if cfg.architecture != "cscdnet":
            raise ValueError(f"a {cfg.architecture} config is no CSCDNet's (rtd_edge.network.build_network)")
        self.cfg = cfg
        self.encoder_goal = Lane(cfg.in_chans, cfg.cscdnet_width)
        self.encoder_current = Lane(cfg.in_chans, cfg.cscdnet_width)
        self.decoder = Decoder(cfg)
        init_weights(self)   # the authors' init too: convs Xavier-uniform (ReLU gain), BatchNorm 1 / 0

    @property
    def classifier(self) -> nn.Conv2d:
        """The last layer: a 1x1 conv to the class logits."""
        return self.decoder.classifier

    def encode_goal(self, goal: torch.Tensor) -> list[torch.Tensor]:
        """The goal lane alone: f1..f6 of the goal image."""
        return self.encoder_goal(goal)

    def from_goal_maps(self, goal_maps: list[torch.Tensor], current: torch.Tensor) -> torch.Tensor:
        """Logits [B, 2, H, W] from the goal lane's maps and the current image [B, 3, H, W]."""
        return self.decoder(goal_maps, self.encoder_current(current))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, 6, H, W]: goal channels first, then current -> logits [B, 2, H, W]."""
        c = self.cfg.in_chans
        return self.from_goal_maps(self.encode_goal(x[:, :c]), x[:, c:])
