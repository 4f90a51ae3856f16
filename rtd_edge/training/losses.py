"""The reference's training loss (cross-entropy plus soft Dice, weights 1 and 1).

The reference sums its Dice over the whole batch, so a sample counts by its pixels, and a small
target next to a large one in the batch counts for little; the paper's mIoU is a mean over
samples, each sample's IoU counting alike. ``dice="sample"`` computes the Dice per sample and
averages it over samples, as the metric does."""

from __future__ import annotations

import torch
import torch.nn.functional as F

DICE_EPS = 1e-7


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, scope: str = "batch") -> torch.Tensor:
    """1 - mean of 2 * sum(p_k y_k) / (sum(p_k + y_k) + eps) over classes (and, ``scope`` "sample", over
    samples), the sums over batch and pixels ("batch") or over each sample's pixels ("sample")."""
    probs = logits.float().softmax(dim=1)                                  # [B, K, H, W]
    onehot = F.one_hot(target, logits.shape[1]).permute(0, 3, 1, 2).to(probs.dtype)
    dims = {"batch": (0, 2, 3), "sample": (2, 3)}[scope]
    dice = 2 * (probs * onehot).sum(dims) / ((probs + onehot).sum(dims) + DICE_EPS)   # [K] or [B, K]
    return 1 - dice.mean()


def rtd_loss(logits: torch.Tensor, target: torch.Tensor, dice: str = "batch") -> torch.Tensor:
    """logits [B, 2, H, W], target [B, H, W] int64 in {0, 1}; ``dice``: the Dice term's scope (recipes.DICE_SCOPES)."""
    return F.cross_entropy(logits.float(), target) + soft_dice_loss(logits, target, dice)
