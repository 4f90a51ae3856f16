"""Every hyperparameter of the network, named once. The defaults are the paper's model."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

# Ablations of the paper's Table 2, as config choices.
VARIANTS = {
    "paper": {},                                  # (iv) serial blocks + cross-attention
    "resblock": {"encoder_block": "residual"},    # (i) residual blocks in the encoder
    "no-ca": {"fusion": "none"},                  # (ii) no cross-attention
    "ca-sa": {"fusion": "cross+self"},            # (iii) cross-attention then self-attention
}


@dataclass(frozen=True)
class RTDConfig:
    # Input
    in_chans: int = 3                     # per image; the network sees goal and current (6 channels)
    input_size: tuple[int, int] = (256, 256)
    num_classes: int = 2                  # background, rearrangement target

    # Serial Encoder (one lane per image, separate weights)
    encoder_block: str = "serial"         # "serial" (CoaT serial blocks) or "residual" (ablation i)
    patch_size: int = 4                   # stage-1 patch embedding; later stages downsample by 2
    embed_dims: tuple[int, ...] = (64, 128, 320, 512)
    serial_depths: tuple[int, ...] = (2, 2, 2, 2)
    num_heads: int = 8
    mlp_ratios: tuple[int, ...] = (8, 8, 4, 4)
    crpe_window: tuple[tuple[int, int], ...] = ((3, 2), (5, 3), (7, 3))  # (kernel, heads)
    patch_norm_eps: float = 1e-5          # LayerNorm after each patch embedding
    block_norm_eps: float = 1e-6          # LayerNorms inside the blocks

    # Correlation layer (FlowNet style, kernel 1) on h2 and h4
    corr_max_displacement: int = 20
    corr_stride: int = 2
    corr_negative_slope: float = 0.1

    # Cross-Attentional Encoder
    fusion: str = "cross"                 # "cross", "none" (ablation ii), "cross+self" (ablation iii)
    fusion_dims: tuple[int, ...] = (64, 128, 320)   # channels after down1, down2, down3
    bottleneck_dim: int = 512                        # channels of z, the fused 8x8 map

    # Decoder (one Conv-Attention block per scale, coarse to fine)
    decoder_dims: tuple[int, ...] = (320, 128, 64, 32)
    decoder_mlp_ratios: tuple[int, ...] = (4, 4, 8, 8)

    # Regularisation: dropout after attention projections and in the MLPs (inactive in eval mode)
    drop_rate: float = 0.1

    @property
    def corr_channels(self) -> int:
        return (2 * (self.corr_max_displacement // self.corr_stride) + 1) ** 2

    @classmethod
    def for_variant(cls, variant: str, **overrides) -> "RTDConfig":
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
        return cls(**{**VARIANTS[variant], **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "RTDConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config fields: {', '.join(sorted(unknown))}")
        # JSON turns tuples into lists; the dataclass is frozen and hashable with tuples.
        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, (list, tuple)) else v
        return cls(**{k: tup(v) for k, v in d.items()})
