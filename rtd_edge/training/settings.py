"""What one run is: its settings, and which of them a resumed run keeps from its state."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from rtd_edge.errors import InputError
from rtd_edge.training.recipes import AUGMENTS, DICE_SCOPES, HEAD_INITS, RECIPES

# Settings a resumed run keeps from its state (the rest, such as --epochs, may change).
# --lr on resume is applied after this, as a new base rate.
RUN_IDENTITY = ("variant", "recipe", "batch_size", "lr", "size", "drop_rate", "patience", "warmup_steps",
                "schedule", "select", "betas", "seed", "max_train_samples", "init", "bf16", "head_init",
                "epoch_samples", "dice", "augment", "align")
# Identity settings with a default: a state that lacks one was trained at that default.
LATER_IDENTITY = {"head_init": "reference", "epoch_samples": None, "dice": "batch", "augment": "paper",
                  "align": False}


@dataclass
class TrainSettings:
    """One run. Fields left None take the recipe's value (rtd_edge/training/recipes.py)."""

    data: str
    out: str
    more_data: tuple[str, ...] = ()       # further dataset folders: their train and valid splits join data's
    variant: str = "paper"
    recipe: str = "paper"
    epochs: int = 100
    batch_size: int = 16
    val_batch_size: int = 16
    lr: float | None = None
    size: int | None = None
    drop_rate: float | None = None
    patience: int | None = None
    warmup_steps: int | None = None
    schedule: str | None = None
    select: str | None = None
    betas: tuple[float, float] | None = None
    head_init: str | None = None          # how a run from scratch starts its classifier (recipes.HEAD_INITS)
    dice: str | None = None               # the loss's soft Dice over the batch or per sample (recipes.DICE_SCOPES)
    augment: str = "paper"                # the training augmentations (recipes.AUGMENTS)
    align: bool = False                   # each current registered to its goal first (a model for --align)
    seed: int = 0
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    epoch_samples: int | None = None      # an epoch of this many samples, walking the split (batches.EpochSlices)
    init: str | None = None               # weights to start from, e.g. a 128x128 run's best.pt
    bf16: bool = True
    workers: int = 1
    checkpoint_every_s: float = 600.0     # state.pt inside an epoch at least this often
    stop_after_steps: int | None = None   # checkpoint and stop after this many steps (this call)

    def __post_init__(self):
        if self.recipe not in RECIPES:
            raise InputError(f"unknown recipe {self.recipe!r}; choose from {', '.join(RECIPES)}")
        recipe = asdict(RECIPES[self.recipe])
        for name, value in recipe.items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self.betas = tuple(self.betas)
        if self.head_init not in HEAD_INITS:
            raise InputError(f"unknown head init {self.head_init!r}; choose from {', '.join(HEAD_INITS)}")
        if self.dice not in DICE_SCOPES:
            raise InputError(f"unknown Dice scope {self.dice!r}; choose from {', '.join(DICE_SCOPES)}")
        if self.augment not in AUGMENTS:
            raise InputError(f"unknown augmentation {self.augment!r}; choose from {', '.join(AUGMENTS)}")
        self.more_data = tuple(self.more_data)
