"""Training recipes: every choice of ``rtd-edge train`` that is not the network, named once.

``paper`` is the authors' released code (docs/reference-architecture.md): Adam 1e-4 with betas
(0.5, 0.999), the linear decay lr * (101 - epoch) / 100, dropout 0.1, 256x256, the best
validation loss kept.

``cpu`` is for a small compute budget (two CPU cores, hours rather than the paper's GPU day),
chosen by measurement (model_card/history.md, "How it was trained"): a ten times higher learning
rate with a linear warm-up and a cosine decay to zero over the run, no dropout (its masks are
drawn by a single-threaded random generator, a large share of a CPU step: benchmarks/train_speed.md;
and a short run underfits rather than overfits), training at 128x128 (a quarter of the pixels;
the network is size-agnostic) and the checkpoint with the best validation mIoU kept. Fine-tune
at 256x256 afterwards with ``--init`` and ``--size 256``.

Both start the classifier of a run from scratch as the authors' code does (``head_init``
"reference"); ``--head-init prior`` starts it at the share of changed pixels instead, which took the
seed's luck out of whether a short run leaves all background (benchmarks/table2.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SCHEDULES = ("linear-decay", "warmup-cosine")
SELECTIONS = ("val_loss", "val_miou")
HEAD_INITS = ("reference", "prior")   # how a run from scratch starts its classifier (rtd_edge.network.start_at_prior)
# What the loss's soft Dice sums over (rtd_edge.training.losses): the batch, each sample, or each sample with a
# pair where nothing changed scored by the change it marks
DICE_SCOPES = ("batch", "sample", "alarm")
# The training augmentations: "paper" jitter, shift and flip; "robot" adds identical pairs and a small
# homography of the current photo (rtd_edge.data.torch_dataset.robot_nuisance).
AUGMENTS = ("paper", "robot")
# The share of changed pixels "prior" starts the classifier at: about the simulator's mean mask cover, 6.2 %
# (dataset.json, generator 1.1.0).
CHANGED_PRIOR = 0.06


@dataclass(frozen=True)
class Recipe:
    lr: float
    schedule: str               # one of SCHEDULES
    warmup_steps: int           # warm-up optimizer steps (warmup-cosine only)
    drop_rate: float            # dropout after attention projections and in the MLPs
    size: int                   # square training (and validation) size in pixels
    select: str                 # which validation figure picks best.pt and counts for patience
    patience: int               # epochs without a better ``select`` figure before stopping
    betas: tuple[float, float] = (0.5, 0.999)
    head_init: str = "reference"  # one of HEAD_INITS: the reference's Xavier init, or at the class prior
    dice: str = "batch"           # one of DICE_SCOPES: the reference's sum over the batch, or per sample


RECIPES = {
    "paper": Recipe(lr=1e-4, schedule="linear-decay", warmup_steps=0, drop_rate=0.1, size=256,
                    select="val_loss", patience=5),
    "cpu": Recipe(lr=1e-3, schedule="warmup-cosine", warmup_steps=150, drop_rate=0.0, size=128,
                  select="val_miou", patience=1000),
}


def lr_factor(schedule: str, step: int, steps_per_epoch: int, total_steps: int, warmup_steps: int) -> float:
    """The learning rate's multiplier at optimizer step ``step`` (from 0)."""
    if schedule == "linear-decay":
        # The released code's lr * (101 - epoch) / 100 for epoch 1..100, stepped once an epoch.
        return max(0.0, (100 - step // steps_per_epoch) / 100)
    if schedule == "warmup-cosine":
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        span = max(1, total_steps - warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup_steps) / span)))
    raise ValueError(f"unknown schedule {schedule!r}; choose from {', '.join(SCHEDULES)}")
