"""The reference's training loss (cross-entropy plus soft Dice, weights 1 and 1).

The reference sums its Dice over the whole batch, so a sample counts by its pixels, and a small
target next to a large one in the batch counts for little; the paper's mIoU is a mean over
samples, each sample's IoU counting alike. ``dice="sample"`` computes the Dice per sample and
averages it over samples, as the metric does.

Per sample, a pair where nothing changed has a change-class Dice of 0 whatever the network marks, so
that term gives it no gradient and only the cross-entropy's pixel mean speaks against a false region
(a 1 % region is 1 % of it). ``dice="alarm"`` scores such a pair's change class as
ALARM_PX / (its marked pixels + ALARM_PX): a false region of ALARM_PX pixels (the false-alarm metric's
smallest region, at 256 x 256) costs it half, as missing half a target would."""

from __future__ import annotations

import torch
import torch.nn.functional as F

DICE_EPS = 1e-7
ALARM_PX = 100   # at 256 x 256; scaled with the pixel count at other sizes


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, scope: str = "batch") -> torch.Tensor:
    """1 - mean of 2 * sum(p_k y_k) / (sum(p_k + y_k) + eps) over classes (and, ``scope`` "sample" or
    "alarm", over samples), the sums over batch and pixels ("batch") or over each sample's pixels; "alarm"
    adds ALARM_PX to both sums of the change class (1) of a sample without a changed pixel."""
    probs = logits.float().softmax(dim=1)                                  # [B, K, H, W]
    onehot = F.one_hot(target, logits.shape[1]).permute(0, 3, 1, 2).to(probs.dtype)
    dims = (0, 2, 3) if scope == "batch" else (2, 3)
    overlap, total = 2 * (probs * onehot).sum(dims), (probs + onehot).sum(dims)   # [K] or [B, K]
    if scope == "alarm":
        nothing_changed = onehot[:, 1].sum((1, 2)) == 0                    # [B]
        smooth = torch.zeros_like(overlap)
        smooth[:, 1] = nothing_changed * ALARM_PX * target[0].numel() / 256**2
        overlap, total = overlap + smooth, total + smooth
    dice = overlap / (total + DICE_EPS)
    return 1 - dice.mean()


def rtd_loss(logits: torch.Tensor, target: torch.Tensor, dice: str = "batch") -> torch.Tensor:
    """logits [B, 2, H, W], target [B, H, W] int64 in {0, 1}; ``dice``: the Dice term's scope (recipes.DICE_SCOPES)."""
    return F.cross_entropy(logits.float(), target) + soft_dice_loss(logits, target, dice)
