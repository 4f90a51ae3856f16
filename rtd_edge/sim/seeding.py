"""Every random choice comes from a generator keyed by what it decides, never by run order.

That is what makes the output independent of the number of workers and of resuming.
"""

from __future__ import annotations

import numpy as np

SPLITS = ("train", "valid", "test")

# Tags keep the streams for different purposes apart.
TAG_ENVIRONMENT = 1
TAG_SAMPLE = 2
TAG_NUISANCE = 3   # the robot profile's pose, light and camera draws (rtd_edge/sim/robot.py)


def rng_for(seed: int, split: str, tag: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, SPLITS.index(split), tag, *keys]))
