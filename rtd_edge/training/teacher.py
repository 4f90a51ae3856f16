"""Soft targets for distillation: a teacher model's change probabilities on dataset splits, made once.

``rtd-edge distill-targets --model paper --data DATA -o DIR`` writes, per split, DIR/SPLIT.npy:
uint8 [N, H, W], round(255 * p) of the teacher's change probability at the dataset's image size,
in the order of the split's sample names; and DIR/targets.json: the teacher (name, the sha256 of
its file, backend, precision), the dataset's identity and each split's sample names, which
``rtd-edge train --teacher DIR`` checks against the dataset it trains on. One byte a pixel keeps
a 10,000-sample split at 655 MB, read through a memory map.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtd_edge.errors import InputError

FORMAT = "rtd-edge-soft-targets/1"
TARGETS_FILE = "targets.json"
LEVELS = 255


def write_soft_targets(detector, data: Path, out: Path, splits: tuple[str, ...], teacher: dict, progress=None) -> dict:
    """Run ``detector`` (a runtime Detector) on every pair of each split; return what targets.json says."""
    from tqdm import tqdm

    from rtd_edge.data.layout import load_sample, sample_names
    from rtd_edge.files.outputs import atomic_path, make_output_folder, one_writer, write_text_atomic
    from rtd_edge.runtime.detector import decide
    from rtd_edge.training.reporting import dataset_identity

    make_output_folder(out)
    with one_writer(out, "soft-targets folder"):
        record = {"format": FORMAT, "teacher": teacher, "data": dataset_identity(data), "splits": {}}
        for split in splits:
            names = sample_names(data / split)
            if not names:
                raise InputError(f"{data / split}: no samples")
            height, width = load_sample(data / split, names[0])[2].shape
            with atomic_path(out / f"{split}.npy") as tmp:
                shape = (len(names), height, width)
                targets = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
                for i, name in enumerate(tqdm(names, desc=f"soft targets {split}", unit="pair", disable=None)):
                    goal, current, mask = load_sample(data / split, name)
                    logits = detector.logits(detector.prepare(goal), detector.prepare(current))
                    probability = decide(logits, detector.info.changed_class, name=detector.name)[0]
                    targets[i] = to_levels(resize_probability(probability, (height, width)))
                targets.flush()
                del targets
            record["splits"][split] = names
            if progress:
                progress(f"distill-targets: {split}: {len(names)} pairs -> {out / (split + '.npy')}")
        write_text_atomic(out / TARGETS_FILE, json.dumps(record, indent=1) + "\n")
    return record


def resize_probability(probability: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A probability map at (height, width): area-averaged down, bilinear up."""
    import cv2

    if probability.shape == size:
        return probability
    shrink = probability.shape[0] > size[0]
    return cv2.resize(probability, size[::-1], interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def to_levels(probability: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(probability, 0.0, 1.0) * LEVELS).astype(np.uint8)


def teacher_identity(folder: Path) -> dict:
    """What a checkpoint records of the soft targets it was distilled from: the teacher, not the folder's path."""
    return {**read_record(folder)["teacher"], "targets": folder.name}


def read_record(folder: Path) -> dict:
    from rtd_edge.files.inputs import open_regular_file

    record_path = folder / TARGETS_FILE
    try:
        with open_regular_file(record_path) as f:
            record = json.loads(f.read())
    except (OSError, ValueError, InputError) as err:
        raise InputError(f"{record_path}: cannot read the soft targets' record ({err})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT or not isinstance(record.get("splits"), dict):
        raise InputError(f"{record_path}: not an rtd-edge soft-targets record")
    return record


def open_soft_targets(folder: Path, data: Path, split: str, names: list[str]) -> np.ndarray:
    """The uint8 [N, H, W] memory map of ``split``, after checking it was made for these samples."""
    stored = read_record(folder)["splits"].get(split)
    if stored is None:
        raise InputError(f"{folder}: no soft targets for the {split} split (rtd-edge distill-targets --splits {split})")
    if stored[:len(names)] != names:
        raise InputError(f"{folder}: its {split} targets were made for other samples than {data / split} holds")
    try:
        targets = np.load(folder / f"{split}.npy", mmap_mode="r")
    except (OSError, ValueError) as err:
        raise InputError(f"{folder / f'{split}.npy'}: cannot read the soft targets ({err})") from None
    if targets.dtype != np.uint8 or targets.ndim != 3 or len(targets) != len(stored):
        raise InputError(f"{folder / f'{split}.npy'}: damaged soft targets ({targets.dtype} {list(targets.shape)})")
    return targets
