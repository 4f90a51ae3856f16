"""The dataset layout: SPLIT/{goal,current,mask}/NAME.png (+ optional meta/NAME.json).

This is the authors' layout; ours adds mask_goal/, mask_current/ and meta/, which the
reader does not need. A mask is 0 (background) and 255 (foreground; 65535 in a 16-bit file),
or 0 and 1; in colour, the brightest channel counts.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from rtd_edge.model.contract import INPUT_SIZE
from rtd_edge.errors import InputError
from rtd_edge.files.inputs import open_regular_file, regular_file
from rtd_edge.runtime.images import read_image

FOLDERS = ("goal", "current", "mask")
DATASET_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def _files(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise InputError(f"{folder}: folder missing (a split needs {'/, '.join(FOLDERS)}/)")
    found: dict[str, Path] = {}
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        path = Path(entry.path)
        if path.suffix.lower() not in DATASET_IMAGE_SUFFIXES or path.name.startswith("."):
            continue  # temporary files of an interrupted write, notes, etc.
        if not entry.is_file():  # from the directory entry: no stat per file unless it is a link
            regular_file(path, "image")  # refuses it (a FIFO would block the reader) in one line
        if path.stem in found:
            raise InputError(f"{path}: two images named {path.stem} (also {found[path.stem].name})")
        found[path.stem] = path
    return found


def sample_names(split_dir: str | Path) -> list[str]:
    """Sorted names of the samples in a split; every name has a goal, current and mask image."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise InputError(f"{split_dir}: split folder missing")
    files = {folder: _files(split_dir / folder) for folder in FOLDERS}
    names = set().union(*files.values())
    for name in sorted(names):
        for folder in FOLDERS:
            if name not in files[folder]:
                other = next(files[f][name] for f in FOLDERS if name in files[f])
                raise InputError(f"{other}: unpaired, no {folder}/{name}.* beside it")
    if not names:
        raise InputError(f"{split_dir}: no samples (goal/, current/ and mask/ are empty)")
    return sorted(names)


def _find(split_dir: Path, folder: str, name: str) -> Path:
    for suffix in DATASET_IMAGE_SUFFIXES:
        path = split_dir / folder / f"{name}{suffix}"
        if path.exists():
            return path
    raise InputError(f"{split_dir / folder / name}.png: missing")


def _read(path: Path, flags: int) -> np.ndarray:
    # The size is checked on the header: a file of another size is refused before it is decoded.
    return read_image(path, flags, size=INPUT_SIZE)


def load_sample(split_dir: str | Path, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(goal BGR uint8 HxWx3, current BGR uint8 HxWx3, mask bool HxW) of one sample."""
    split_dir = Path(split_dir)
    goal = _read(_find(split_dir, "goal", name), cv2.IMREAD_COLOR)
    current = _read(_find(split_dir, "current", name), cv2.IMREAD_COLOR)
    mask_path = _find(split_dir, "mask", name)
    return goal, current, foreground(_read(mask_path, cv2.IMREAD_UNCHANGED), mask_path)


def foreground(mask: np.ndarray, path: Path) -> np.ndarray:
    """The foreground of the mask image ``path`` holds: its pixels of value 255 (the full scale) or 1 on 0.
    Any other value (a grey, a lossy JPEG's) is refused rather than thresholded: a threshold read a mask of
    0 and 1 as empty, and the scores as 0, without a word."""
    if mask.ndim == 3:  # a colour mask: foreground where any channel is bright
        mask = mask[:, :, :3].max(axis=2)
    full = np.iinfo(mask.dtype).max
    top = mask.max()
    # top 0: an empty mask, a pair where nothing was moved (the robot profile's no-change pairs)
    if top not in (0, 1, full) or (top and np.count_nonzero(mask) != np.count_nonzero(mask == top)):
        values = np.unique(mask)
        shown = ", ".join(map(str, values[:4])) + (", ..." if len(values) > 4 else "")
        raise InputError(f"{path}: a mask holds 0 and {full}, or 0 and 1; this one holds {shown}")
    return mask != 0


def load_meta(split_dir: str | Path, name: str) -> dict | None:
    """The sample's meta record, or None where the layout has none (the authors' dataset)."""
    path = Path(split_dir) / "meta" / f"{name}.json"
    if not path.exists():
        return None
    try:
        with open_regular_file(path, "meta file") as f:
            return json.loads(f.read())
    except (OSError, ValueError, RecursionError) as err:   # RecursionError: JSON nested too deep
        raise InputError(f"{path}: unreadable meta ({err})") from None
