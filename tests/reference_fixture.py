"""The parity fixture of docs/parity-fixture.md, rebuilt inside the repository.

``build_authors_state_dict`` draws every tensor of the authors' checkpoint from the seeded
rule, so a test holds exactly the checkpoint ``expected_logits.npy`` belongs to.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np
import torch

from rtd_edge.network.checkpoint import authors_schema

from rtd_edge.model.contract import reference_pair

GOAL, CURRENT = reference_pair()
EXPECTED_LOGITS = Path(__file__).parent / "fixtures" / "reference" / "expected_logits.npy"


def seeded_value(key: str, shape: list[int]) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(key.encode("utf-8")))
    if key.endswith("num_batches_tracked"):
        return np.zeros(shape, dtype=np.int64)
    if key.endswith("running_var"):
        value = 0.5 + rng.random(shape)
    elif key.endswith("running_mean"):
        value = 0.1 * rng.standard_normal(shape)
    elif "cls_token" in key:
        value = 0.02 * rng.standard_normal(shape)
    elif len(shape) == 1 and key.endswith(".weight"):
        value = 1.0 + 0.1 * rng.standard_normal(shape)
    elif len(shape) == 1 and key.endswith(".bias"):
        value = 0.02 * rng.standard_normal(shape)
    else:
        value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[1:]))
    return value.astype(np.float64).astype(np.float32)


def build_authors_state_dict() -> dict[str, torch.Tensor]:
    entries = authors_schema()
    state = {e["key"]: torch.from_numpy(seeded_value(e["key"], e["shape"]))
             for e in entries if "alias_of" not in e}
    for e in entries:
        if "alias_of" in e:
            state[e["key"]] = state[e["alias_of"]]
    return {e["key"]: state[e["key"]] for e in entries}   # the authors' key order


def fixture_input() -> np.ndarray:
    """The reference's input contract: imread BGR, /128 - 1, CHW, goal then current -> [1, 6, H, W]."""
    goal = cv2.imread(str(GOAL), cv2.IMREAD_COLOR).astype(np.float32) / 128.0 - 1.0
    cur = cv2.imread(str(CURRENT), cv2.IMREAD_COLOR).astype(np.float32) / 128.0 - 1.0
    return np.concatenate([goal.transpose(2, 0, 1), cur.transpose(2, 0, 1)])[None]


if __name__ == "__main__":
    # python tests/reference_fixture.py OUT.pth: the seeded checkpoint, for CI's benchmark run.
    import sys

    torch.save(build_authors_state_dict(), sys.argv[1])
