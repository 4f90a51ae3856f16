"""The authors' layout on disk: OUT/SPLIT/{goal,current,mask,mask_goal,mask_current,meta}/NAME.*

A sample is finished when its meta file exists: the images are written first, each
atomically, and the meta last, so an interrupted run never leaves a sample that looks done.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtd_edge.files.outputs import save_image, write_text_atomic
from rtd_edge.sim.sample import Sample

IMAGE_FOLDERS = ("goal", "current", "mask", "mask_goal", "mask_current")


def meta_path(split_dir: Path, name: str) -> Path:
    return split_dir / "meta" / f"{name}.json"


def is_finished(split_dir: Path, name: str) -> bool:
    return meta_path(split_dir, name).exists()


def make_folders(split_dir: Path) -> None:
    for folder in IMAGE_FOLDERS + ("meta",):
        (split_dir / folder).mkdir(parents=True, exist_ok=True)


def write_sample(split_dir: Path, name: str, sample: Sample) -> None:
    to_png = lambda mask: mask.astype(np.uint8) * 255  # noqa: E731
    images = {"goal": sample.goal, "current": sample.current,
              "mask": to_png(sample.mask),
              "mask_goal": to_png(sample.mask_goal), "mask_current": to_png(sample.mask_current)}
    for folder in IMAGE_FOLDERS:
        save_image(split_dir / folder / f"{name}.png", images[folder])
    write_text_atomic(meta_path(split_dir, name), json.dumps(sample.meta, indent=1, sort_keys=True) + "\n")
