"""Conv-Attention, the building block of CoaT (Xu et al. 2021) that the paper's encoder and decoder use.

Tokens are [B, N, C] with N = P + H*W: P prefix tokens (the CLS token in the encoder, none
in the decoder) followed by the image tokens in row-major order.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


# Both layout changes are written as 4-D NHWC <-> NCHW permutes (not 3-D transposes): ONNX
# Runtime then folds the map -> tokens Transpose after a convolution into the convolution's
# own output reorder (one pass over the tensor instead of two).
def tokens_to_map(tokens: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, H*W, C] image tokens -> [B, C, H, W] map."""
    B, _, C = tokens.shape
    return tokens.reshape(B, size[0], size[1], C).permute(0, 3, 1, 2)


def map_to_tokens(feat: torch.Tensor) -> torch.Tensor:
    """[B, C, H, W] map -> [B, H*W, C] tokens."""
    B, C, H, W = feat.shape
    return feat.permute(0, 2, 3, 1).reshape(B, H * W, C)


class DepthwiseConv2d(nn.Conv2d):
    """A depthwise conv that runs in float32 under autocast (training), unchanged otherwise.

    On CPUs, the bfloat16 depthwise kernels are slower forward and backward than the float32
    ones on the channels-last maps that ``tokens_to_map`` already gives, by more than the casts
    to float32 and back cost (benchmarks/train_speed.md); eval-mode graphs and exports never
    see autocast.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_autocast_enabled(x.device.type):
            with torch.autocast(x.device.type, enabled=False):
                return super().forward(x.float())
        return super().forward(x)


class ConvPosEnc(nn.Module):
    """Convolutional position encoding: a depthwise conv on the image tokens, added to them."""

    def __init__(self, dim: int, kernel: int = 3, num_prefix_tokens: int = 1):
        super().__init__()
        self.num_prefix_tokens = num_prefix_tokens
        self.proj = DepthwiseConv2d(dim, dim, kernel, 1, kernel // 2, groups=dim)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        p = self.num_prefix_tokens
        prefix, img = x[:, :p], x[:, p:]                 # [B, P, C], [B, H*W, C]
        # The residual is added in token layout: the same sum, one layout change fewer.
        img = img + map_to_tokens(self.proj(tokens_to_map(img, size)))
        return torch.cat([prefix, img], dim=1) if p else img


class ConvRelPosEnc(nn.Module):
    """Convolutional relative position encoding: q * depthwise-conv(v), heads split over windows.

    The heads are split into groups (2, 3, 3 by default) whose values are convolved with
    kernels 3, 5 and 7. Prefix tokens get a zero term.
    """

    def __init__(self, head_dim: int, windows: tuple[tuple[int, int], ...], num_prefix_tokens: int = 1):
        super().__init__()
        self.num_prefix_tokens = num_prefix_tokens
        self.kernels = [kernel for kernel, _ in windows]
        self.window_splits = [heads * head_dim for _, heads in windows]
        self.splits = list(self.window_splits)
        self.conv_list = nn.ModuleList(
            DepthwiseConv2d(ch, ch, kernel, 1, kernel // 2, groups=ch)
            for (kernel, _), ch in zip(windows, self.splits)
        )

    def forward(self, q: torch.Tensor, v: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """q, v [B, N, C] with channel = head * Ch + c -> [B, N, C]."""
        p = self.num_prefix_tokens
        v_map = tokens_to_map(v[:, p:], size)                               # [B, C, H, W]
        if len(self.conv_list) == 1:                                        # windows merged for inference
            conv_v = self.conv_list[0](v_map)
        else:
            groups = torch.split(v_map, self.splits, dim=1)
            conv_v = torch.cat([conv(g) for conv, g in zip(self.conv_list, groups)], dim=1)
        ev = q[:, p:] * map_to_tokens(conv_v)                               # [B, H*W, C]
        return F.pad(ev, (0, 0, p, 0)) if p else ev                         # zero rows for prefix


    @torch.no_grad()
    def merge_windows(self) -> None:
        """Replace the per-window convs by one depthwise conv of the largest kernel (for inference).

        Smaller kernels are zero-padded to the largest, centred: every output is the same sum
        (plus exact zeros), computed by one Conv instead of Split, three Convs and a Concat.
        """
        kernel = max(conv.kernel_size[0] for conv in self.conv_list)
        channels = sum(self.splits)
        merged = nn.Conv2d(channels, channels, kernel, 1, kernel // 2, groups=channels)
        merged.weight.zero_()
        start = 0
        for conv in self.conv_list:
            n, k = conv.out_channels, conv.kernel_size[0]
            o = (kernel - k) // 2
            merged.weight[start:start + n, :, o:o + k, o:o + k] = conv.weight
            merged.bias[start:start + n] = conv.bias
            start += n
        self.conv_list = nn.ModuleList([merged])
        self.splits = [channels]

    @torch.no_grad()
    def split_windows(self) -> None:
        """Undo ``merge_windows``: the per-window convs, cut back out of the merged kernel (copies, so exact)."""
        merged = self.conv_list[0]
        kernel = merged.kernel_size[0]
        convs, start = nn.ModuleList(), 0
        for k, n in zip(self.kernels, self.window_splits):
            conv = DepthwiseConv2d(n, n, k, 1, k // 2, groups=n).to(merged.weight)
            o = (kernel - k) // 2
            conv.weight.copy_(merged.weight[start:start + n, :, o:o + k, o:o + k])
            conv.bias.copy_(merged.bias[start:start + n])
            convs.append(conv)
            start += n
        self.conv_list = convs
        self.splits = list(self.window_splits)


def block_diagonal(size: int, block: int, device=None, dtype=None) -> torch.Tensor:
    """[size, size]: ones in the diagonal blocks of ``block`` x ``block``, zeros elsewhere.

    Built from aranges, not stored: an exported graph carries no [C, C] constants (ONNX
    Runtime folds the few small ops once at load).
    """
    group = torch.arange(size, device=device) // block
    return (group[:, None] == group[None, :]).to(dtype)


class FactorAttnConvRelPosEnc(nn.Module):
    """Factorized attention q @ (softmax_N(k)^T @ v) per head, linear in N, plus the crpe term."""

    def __init__(self, dim: int, num_heads: int, crpe: ConvRelPosEnc, drop: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        self.proj_drop = nn.Dropout(drop)
        self.crpe = crpe
        self.heads_merged = False                       # set by merge_heads (inference only)
        self.qkv_split: nn.ModuleList | None = None     # set by split_qkv (inference only)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        B, N, C = x.shape
        if self.qkv_split is None:
            q, k, v = self.qkv(x).chunk(3, dim=-1)                     # [B, N, C], channel = head*Ch + c
        else:
            q, k, v = (linear(x) for linear in self.qkv_split)
        if not self.heads_merged:
            heads = lambda t: t.reshape(B, N, self.num_heads, C // self.num_heads).transpose(1, 2)  # noqa: E731
            # softmax over the N tokens, taken on k^T so that it runs along the last axis (fast in ONNX Runtime)
            kv = heads(k).transpose(2, 3).softmax(dim=-1) @ heads(v)       # [B, h, Ch, Ch]
            factor_att = (heads(q) @ kv).transpose(1, 2).reshape(B, N, C)  # heads merged head-major
        else:
            # All heads in one product: the softmax is per channel anyway, and the block-diagonal
            # mask zeroes the cross-head terms, so each output sums exactly the same products.
            mask = block_diagonal(C, C // self.num_heads, x.device, x.dtype)
            kv = (k.transpose(1, 2).softmax(dim=-1) @ v) * mask            # [B, C, C]
            factor_att = q @ kv                                            # [B, N, C]
        x = self.scale * factor_att + self.crpe(q, v, size)            # crpe works on [B, N, C]
        return self.proj_drop(self.proj(x))

    @torch.no_grad()
    def split_qkv(self) -> None:
        """Three Linear layers of the qkv weight's thirds (for inference): the same products,
        written by three matrix multiplies into their own tensors instead of one and a Split."""
        C = self.proj.in_features
        self.qkv_split = nn.ModuleList()
        for i in range(3):
            linear = nn.Linear(C, C).to(self.qkv.weight)
            linear.weight.copy_(self.qkv.weight[i * C:(i + 1) * C])
            linear.bias.copy_(self.qkv.bias[i * C:(i + 1) * C])
            self.qkv_split.append(linear)
        del self.qkv

    @torch.no_grad()
    def join_qkv(self) -> None:
        """Undo ``split_qkv``: the one qkv Linear of the three (its rows concatenated, so exact)."""
        C = self.proj.in_features
        self.qkv = nn.Linear(C, 3 * C).to(self.proj.weight)
        self.qkv.weight.copy_(torch.cat([linear.weight for linear in self.qkv_split]))
        self.qkv.bias.copy_(torch.cat([linear.bias for linear in self.qkv_split]))
        self.qkv_split = None

    def merge_heads(self) -> None:
        """Compute all heads with [C, C] products and a block-diagonal mask (for inference).

        h times the multiply-adds of the two small products, but no head split or merge: where
        the maps are large and the channels few, the saved layout shuffles cost more.
        """
        self.heads_merged = True


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()                             # exact (erf) GELU, as the reference
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class ConvAttentionBlock(nn.Module):
    """CoaT's serial block: cpe, then pre-norm factorized attention with crpe, then pre-norm MLP.

    ``cpe`` and ``crpe`` are passed in because the encoder shares one instance of each between
    the blocks of a stage (as the reference does); the decoder gives each block its own.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int, cpe: ConvPosEnc,
                 crpe: ConvRelPosEnc, norm_eps: float = 1e-6, drop: float = 0.0):
        super().__init__()
        self.cpe = cpe
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = FactorAttnConvRelPosEnc(dim, num_heads, crpe, drop)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, dim * mlp_ratio, drop)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        x = self.cpe(x, size)
        x = x + self.attn(self.norm1(x), size)
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    """Conv with kernel = stride = patch (1 in the decoder), then tokens and LayerNorm."""

    def __init__(self, in_chans: int, dim: int, patch: int, norm_eps: float = 1e-5):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, patch, patch)
        self.norm = nn.LayerNorm(dim, eps=norm_eps)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        x = self.proj(x)                                 # [B, C, H/p, W/p]
        size = (x.shape[2], x.shape[3])
        return self.norm(map_to_tokens(x)), size         # [B, H*W/p^2, C]
