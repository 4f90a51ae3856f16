"""Checking an exported model before anyone uses it: ONNX's checker, then ONNX Runtime against PyTorch."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.model import contract
from rtd_edge.errors import InputError

MAX_LOGIT_DIFF = 1e-4        # a network's own export_tolerance, where it declares one, replaces it
MIN_MASK_AGREEMENT = 0.9999


def logit_tolerance(model) -> float:
    """The largest |logit difference| an export of ``model`` may show against PyTorch."""
    return getattr(model, "export_tolerance", MAX_LOGIT_DIFF)


@dataclass
class PairCheck:
    name: str
    max_abs_diff: float
    mask_agreement: float
    tolerance: float = MAX_LOGIT_DIFF

    @property
    def passed(self) -> bool:
        return self.max_abs_diff <= self.tolerance and self.mask_agreement >= MIN_MASK_AGREEMENT


def normalize(bgr: np.ndarray) -> np.ndarray:
    """uint8 HxWx3 BGR -> float32 [1, 3, H, W] by the reference's contract."""
    return contract.normalize_pixels(bgr, contract.SCALE, contract.OFFSET).transpose(2, 0, 1)[None]


def verification_pairs(size: tuple[int, int], random_pairs: int = 3, seed: int = 0) -> dict[str, tuple]:
    """The authors' fixture pair (resized if the model's size differs) and seeded random pairs."""
    goal_path, current_path = contract.reference_pair()
    pairs = {}
    goal = cv2.imread(str(goal_path), cv2.IMREAD_COLOR)
    current = cv2.imread(str(current_path), cv2.IMREAD_COLOR)
    if goal.shape[:2] != size:
        goal = cv2.resize(goal, size[::-1], interpolation=cv2.INTER_AREA)
        current = cv2.resize(current, size[::-1], interpolation=cv2.INTER_AREA)
    pairs["fixture"] = (normalize(goal), normalize(current))
    rng = np.random.default_rng(seed)
    for i in range(random_pairs):
        g, c = (rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(2))
        pairs[f"random{i}"] = (normalize(g), normalize(c))
    return pairs


def check_finite_weights(state_dict: dict, source: str) -> None:
    """Refuse weights holding NaN or infinity: the comparison with PyTorch would fail on NaN
    outputs and blame the export, not the checkpoint."""
    bad = [key for key, value in state_dict.items() if value.is_floating_point() and not value.isfinite().all()]
    if bad:
        raise InputError(f"{source}: the weights are not finite (NaN or infinity in {len(bad)} tensor(s), "
                         f"first {bad[0]!r}); nothing to export")


def compare(name: str, reference: np.ndarray, candidate: np.ndarray, tolerance: float = MAX_LOGIT_DIFF) -> PairCheck:
    agreement = float((reference.argmax(1) == candidate.argmax(1)).mean())
    return PairCheck(name, float(np.abs(reference - candidate).max()), agreement, tolerance)


def check_onnx_file(path: Path) -> None:
    """onnx.checker's full check (it also runs shape inference); raises on an invalid model."""
    import onnx

    onnx.checker.check_model(str(path), full_check=True)


def run_onnxruntime(path: Path, pairs: dict[str, tuple]) -> dict[str, np.ndarray]:
    from rtd_edge.runtime.backends.onnxruntime import open_session

    session = open_session(path)
    goal_name, current_name = contract.INPUT_NAMES
    return {name: session.run([contract.OUTPUT_NAME], {goal_name: g, current_name: c})[0]
            for name, (g, c) in pairs.items()}
