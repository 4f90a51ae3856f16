"""Weight averaging: one network whose weights are a weighted mean of several checkpoints' (a "model soup",
Wortsman et al. 2022; with two, a model and its fine-tuned self, "WiSE-FT", Wortsman et al. 2022).

It works for checkpoints that descend from one training run (fine-tuned from the same weights at a small
learning rate): they lie in one basin of the loss, so the mean of their weights is a network as good as
the line between them, often better, at the cost of one. Runs from different starts do not average.

Floating-point tensors (weights, BatchNorm statistics) are averaged in float32; integer buffers (BatchNorm's
step counters) are the first checkpoint's. A checkpoint with a decision shift folded into its classifier
(a bundled model, or ``evaluation.decision``'s output) brings its shift in with its weight; choose the
average's own shift after (``scripts/ship_model.sh`` does).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from rtd_edge.errors import InputError
from rtd_edge.network import Network
from rtd_edge.network.checkpoint import LoadedCheckpoint, load_checkpoint, network_of
from rtd_edge.network.weight_map import state_sha256


def shares_of(weights: list[float] | None, count: int) -> list[float]:
    """``weights`` (one per checkpoint, positive; None: equal) normalised to sum to 1."""
    if count < 2:
        raise InputError(f"averaging needs two checkpoints or more, got {count}")
    if weights is None:
        return [1.0 / count] * count
    if len(weights) != count:
        raise InputError(f"--weights: {len(weights)} given for {count} checkpoints; give one for each")
    for w in weights:
        if not (math.isfinite(w) and w > 0):
            raise InputError(f"--weights: each must be a positive finite number, got {w}")
    total = sum(weights)
    if not math.isfinite(total):
        raise InputError(f"--weights: their sum is not a finite number ({total}); scale them down")
    return [w / total for w in weights]


def _check_alike(first: LoadedCheckpoint, other: LoadedCheckpoint, first_path: Path, other_path: Path) -> None:
    """Both checkpoints describe one network: the same config, names and shapes."""
    a, b = first.config.to_dict(), other.config.to_dict()
    differing = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    if differing:
        key = differing[0]
        raise InputError(f"{other_path}: another network than {first_path} ({key}: {b.get(key)!r} against "
                         f"{a.get(key)!r}); only checkpoints of one network average")
    # load_checkpoint checks no names against the config (network_of does, for the first one only)
    odd = sorted(first.state_dict.keys() ^ other.state_dict.keys())
    if odd:
        raise InputError(f"{other_path}: its tensors are not {first_path}'s (one holds {odd[0]!r}, the other not)")
    for key, value in first.state_dict.items():
        if other.state_dict[key].shape != value.shape:
            raise InputError(f"{other_path}: its {key!r} does not match {first_path}'s")


@torch.no_grad()
def average(paths: list[Path], weights: list[float] | None = None) -> tuple[Network, dict]:
    """The averaged network (eval mode) and the meta that says what it was made of."""
    shares = shares_of(weights, len(paths))
    loaded = [load_checkpoint(p) for p in paths]
    for other, path in zip(loaded[1:], paths[1:]):
        _check_alike(loaded[0], other, paths[0], path)
    state = {}
    for key, value in loaded[0].state_dict.items():
        if value.is_floating_point():
            state[key] = sum(s * c.state_dict[key].float() for s, c in zip(shares, loaded))
        else:
            state[key] = value
    first = loaded[0]
    network = network_of(LoadedCheckpoint(first.config, state, {}, [], first.format), str(paths[0]))
    variants = {c.meta.get("variant") for c in loaded}
    meta = {**({"variant": variants.pop()} if len(variants) == 1 and None not in variants else {}), "averaged": [
        {"checkpoint": str(p), "share": s, "weights_sha256": state_sha256(c.state_dict),
         **({"decision_shift": c.meta["decision_shift"]["shift"]} if "decision_shift" in c.meta else {})}
        for p, s, c in zip(paths, shares, loaded)]}
    return network, meta
