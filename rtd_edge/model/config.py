"""Every hyperparameter of the network, named once. The defaults are the paper's model."""

from __future__ import annotations

import dataclasses
import json
import reprlib
from dataclasses import dataclass

from rtd_edge.errors import is_whole_number
from rtd_edge.model.contract import MAX_INPUT_SIDE

# Bounds on a config, which a checkpoint file supplies: beyond them the network would take more
# memory to build or run than any robot has (the paper's model is well inside them).
MAX_IN_CHANS = 4
MAX_CLASSES = 256
MAX_PATCH = 16
MAX_WIDTH = 1024        # channels of any stage
MAX_DEPTH = 8           # blocks per encoder stage
MAX_RATIO = 8           # MLP expansion
MAX_HEADS = 64
MAX_KERNEL = 15
MAX_RADIUS = 32         # correlation displacements each way: (2 * 32 + 1) ** 2 channels
MAX_NAME_CHARS = 64
STAGES = 4              # encoder stages and decoder stages; the cross-attentional encoder has one fewer
DETAIL_STRIDE = 4       # the detail path's maps are 1/4 of the input's side

# The edge network: the same architecture at a CPU's budget, chosen from measured candidates
# (benchmarks/edge_candidates.py; model_card/history.md, "Design", says why each field).
SMALL = {
    "patch_size": 8,                              # 32x32 stage-1 tokens from the full 256x256 image
    "embed_dims": (32, 64, 160, 256), "serial_depths": (1, 1, 1, 1), "mlp_ratios": (4, 4, 4, 4),
    "corr_max_displacement": 8,                   # 81 displacements: +-4 cells of the coarser maps
    "fusion_dims": (32, 64, 160), "bottleneck_dim": 256,
    "decoder_dims": (160, 64, 32, 16), "decoder_mlp_ratios": (4, 4, 4, 4),
    "detail_dim": 32, "detail_depth": 1,          # stride-4 maps per lane: the targets a few pixels wide
    "head_stride": 4,                             # logits at the detail maps' scale, upsampled: 2 channels, not 16
}

# Networks by name: the paper's model, the ablations of its Table 2, and the edge network.
VARIANTS = {
    "paper": {},                                  # (iv) serial blocks + cross-attention
    "resblock": {"encoder_block": "residual"},    # (i) residual blocks in the encoder
    "no-ca": {"fusion": "none"},                  # (ii) no cross-attention
    "ca-sa": {"fusion": "cross+self"},            # (iii) cross-attention then self-attention
    "small": SMALL,                               # the edge network
    "small-deep": {**SMALL, "serial_depths": (2, 2, 2, 2)},   # issue 46's design step: two blocks a stage
    "cscdnet": {"architecture": "cscdnet"},       # the paper's comparison (rtd_edge/network/cscdnet.py)
}
# The networks the fields below can describe: the paper's architecture, and CSCDNet, whose widths are
# ResNet-18's (of these fields it takes in_chans, input_size, num_classes and the correlation's).
ARCHITECTURES = ("rtd", "cscdnet")
CSCDNET_STRIDE = 64   # its deepest maps are 1/64 of the input's side


@dataclass(frozen=True)
class RTDConfig:
    architecture: str = "rtd"             # ARCHITECTURES
    cscdnet_width: int = 64               # cscdnet: its first width (ResNet-18's); the others 2, 4, 8, 16 times it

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

    # Detail path (not in the paper): a stride-4 conv stem per lane whose maps, and their difference,
    # refine the decoder's output where coarse patches blur small targets. 0: none (the paper).
    detail_dim: int = 0
    detail_depth: int = 0                 # 3x3 convs at stride 4 after the stem's two: a wider view per cell

    # Where the segmentation head runs: at 1/head_stride of the input, its two-class logits then
    # upsampled bilinearly (1: at full size, as the paper, on the decoder's upsampled channels).
    head_stride: int = 1

    # Regularisation: dropout after attention projections and in the MLPs (inactive in eval mode)
    drop_rate: float = 0.1

    def __post_init__(self):
        """Every field's type and range, so that any config builds a network of bounded size.

        Raises ValueError naming the field (a checkpoint reader words it as the file's problem).
        """
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"config architecture must be one of {', '.join(ARCHITECTURES)}, got "
                             f"{_short(self.architecture)}")
        _int("cscdnet_width", self.cscdnet_width, 1, MAX_WIDTH // 16)
        _int("in_chans", self.in_chans, 1, MAX_IN_CHANS)
        _int("num_classes", self.num_classes, 1, MAX_CLASSES)
        _name("encoder_block", self.encoder_block)
        _name("fusion", self.fusion)
        _int("patch_size", self.patch_size, 1, MAX_PATCH)
        heads = _int("num_heads", self.num_heads, 1, MAX_HEADS)
        for name, count in (("embed_dims", STAGES), ("fusion_dims", STAGES - 1), ("decoder_dims", STAGES)):
            dims = _ints(name, getattr(self, name), count, 1, MAX_WIDTH)
            if name != "fusion_dims" and any(d % heads for d in dims):
                raise ValueError(f"config {name} {list(dims)}: each must be a multiple of num_heads {heads}")
        _int("bottleneck_dim", self.bottleneck_dim, 1, MAX_WIDTH)
        _ints("serial_depths", self.serial_depths, STAGES, 1, MAX_DEPTH)
        _ints("mlp_ratios", self.mlp_ratios, STAGES, 1, MAX_RATIO)
        _ints("decoder_mlp_ratios", self.decoder_mlp_ratios, STAGES, 1, MAX_RATIO)
        self._check_windows(heads)
        stride = self.patch_size * 2 ** (STAGES - 1)  # the patch embedding, then halving per stage
        size = _ints("input_size", self.input_size, 2, stride, MAX_INPUT_SIDE)
        if any(side % stride for side in size):
            raise ValueError(f"config input_size {list(size)}: each side must be a multiple of {stride} "
                             f"(patch_size {self.patch_size} times {2 ** (STAGES - 1)})")
        if self.architecture == "cscdnet" and any(side % CSCDNET_STRIDE for side in size):
            raise ValueError(f"config input_size {list(size)}: each side must be a multiple of {CSCDNET_STRIDE} "
                             f"for cscdnet")
        if _int("detail_dim", self.detail_dim, 0, MAX_WIDTH) and self.patch_size % DETAIL_STRIDE:
            raise ValueError(f"config detail_dim {self.detail_dim} needs a patch_size that is a multiple of "
                             f"{DETAIL_STRIDE} (the detail maps' stride), got {self.patch_size}")
        _int("detail_depth", self.detail_depth, 0, MAX_DEPTH)
        last_upsample = DETAIL_STRIDE if self.detail_dim else self.patch_size   # the decoder's last step
        if last_upsample % _int("head_stride", self.head_stride, 1, MAX_PATCH):
            raise ValueError(f"config head_stride {self.head_stride} must divide {last_upsample}, the decoder's "
                             f"last upsampling")
        _number("patch_norm_eps", self.patch_norm_eps, 0, 1, low_open=True)
        _number("block_norm_eps", self.block_norm_eps, 0, 1, low_open=True)
        _int("corr_stride", self.corr_stride, 1, MAX_RADIUS)
        _int("corr_max_displacement", self.corr_max_displacement, 0, MAX_RADIUS * self.corr_stride)
        _number("corr_negative_slope", self.corr_negative_slope, 0, 1)
        _number("drop_rate", self.drop_rate, 0, 1, high_open=True)

    def _check_windows(self, heads: int) -> None:
        """crpe_window: (odd kernel, heads) pairs whose heads add up to num_heads."""
        windows = self.crpe_window
        if not (isinstance(windows, tuple) and 1 <= len(windows) <= heads
                and all(isinstance(w, tuple) and len(w) == 2 for w in windows)):
            raise ValueError(f"config crpe_window must list 1 to {heads} (kernel, heads) pairs, got {_short(windows)}")
        for kernel, window_heads in windows:
            if _int("crpe_window kernel", kernel, 1, MAX_KERNEL) % 2 == 0:
                raise ValueError(f"config crpe_window kernel {kernel} must be odd")
            _int("crpe_window heads", window_heads, 1, heads)
        if sum(w[1] for w in windows) != heads:
            raise ValueError(f"config crpe_window heads {[w[1] for w in windows]} must add up to num_heads {heads}")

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
        """A config from JSON or a checkpoint; ValueError on anything ``__post_init__`` refuses."""
        if not isinstance(d, dict):
            raise ValueError(f"config must be a mapping of fields, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = {str(k)[:MAX_NAME_CHARS] for k in d if k not in names}
        if unknown:
            raise ValueError(f"unknown config fields: {', '.join(sorted(unknown))}")
        return cls(**{k: _tuples(v) for k, v in d.items()})


def _tuples(value):
    """JSON turns tuples into lists; the dataclass is frozen and hashable with tuples.

    Two levels (crpe_window's pairs) and no more, so a deeply nested value stays a list that
    validation refuses instead of recursing until Python's stack runs out.
    """
    if not isinstance(value, (list, tuple)):
        return value
    return tuple(tuple(x) if isinstance(x, (list, tuple)) else x for x in value)


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 3, 40, 40


def _short(value) -> str:
    """A value for an error line: nesting and length cut short, as a hostile file may make them."""
    try:
        return _SHORT.repr(value)
    except ValueError:  # an integer with more digits than Python converts to text
        return f"a {type(value).__name__} too long to show"


def _int(name: str, value, low: int, high: int) -> int:
    if not is_whole_number(value, low, high):
        raise ValueError(f"config {name} must be an integer from {low} to {high}, got {_short(value)}")
    return value


def _ints(name: str, value, count: int, low: int, high: int) -> tuple[int, ...]:
    if not (isinstance(value, tuple) and len(value) == count):
        raise ValueError(f"config {name} must list {count} integers, got {_short(value)}")
    for item in value:
        _int(name, item, low, high)
    return value


def _number(name: str, value, low: float, high: float, low_open: bool = False, high_open: bool = False) -> None:
    # Comparisons with finite bounds are false for NaN and infinities, and exact for huge integers.
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (
        (low < value if low_open else low <= value) and (value < high if high_open else value <= high))
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"config {name} must be a number in {interval}, got {_short(value)}")


def _name(name: str, value) -> None:
    if not (isinstance(value, str) and 0 < len(value) <= MAX_NAME_CHARS):
        raise ValueError(f"config {name} must be a name of at most {MAX_NAME_CHARS} characters, got {_short(value)}")
