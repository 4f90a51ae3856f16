"""The torch backend: a PyTorch checkpoint in the runtime's pipeline (needs the [train] extra).

A checkpoint carries no ONNX metadata: it has the reference's contract (normalization, class
order) at the input size its config records, the size it was trained at.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rtd_edge.errors import RuntimeFailure, first_line
from rtd_edge.runtime.detector import Detector
from rtd_edge.runtime.images import normalized
from rtd_edge.model.contract import REFERENCE


def native_precisions() -> tuple[str, ...]:
    return ("float32",)


def open_model(path: Path, threads: int | None, precision: str = "float32") -> Detector:
    logits = CheckpointLogits(path, threads)
    info = dataclasses.replace(REFERENCE, input_size=tuple(logits.model.cfg.input_size))

    def pair_logits(goal, current):   # the runtime's pixels, normalized as the contract says
        return logits(normalized(goal, info), normalized(current, info))
    return Detector(info, str(path), pair_logits, backend="torch")


class CheckpointLogits:
    """Logits from a PyTorch checkpoint: float32 [1, 3, h, w] goal and current -> [1, 2, h, w]."""

    def __init__(self, path: Path, threads: int | None = None):
        import torch   # runtime.backends.choose said so in one line where it is not installed

        from rtd_edge.network.checkpoint import load_model

        if threads:
            torch.set_num_threads(threads)
        self.name = str(path)
        self._torch = torch
        self.model = load_model(path)

    def __call__(self, goal, current):
        torch = self._torch
        # The checkpoint's forward takes goal then current stacked as 6 channels.
        x = torch.cat([torch.from_numpy(goal), torch.from_numpy(current)], dim=1)
        try:
            with torch.inference_mode():
                return self.model(x).float().numpy()
        except RuntimeError as err:
            raise RuntimeFailure(f"{self.name}: inference failed ({first_line(err)})") from None
