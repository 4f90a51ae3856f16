"""The torch Dataset: a sample as the model's input [6, H, W] float32 and its mask [H, W] int64."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from rtd_edge.model.contract import OFFSET, SCALE, normalize_pixels
from rtd_edge.data.layout import load_sample, sample_names
from rtd_edge.runtime import align as registration

MAX_SHIFT_PX = 8
BRIGHTNESS = 20.0  # +- levels of 255
CONTRAST = (0.8, 1.2)

# --augment robot (rtd_edge.training.recipes.AUGMENTS): what a robot's camera does between two photos, on top of the above.
IDENTICAL_SHARE = 0.05     # pairs made of one photo twice (each jittered alone), with an empty mask
WARP_SHARE = 0.5           # pairs whose current (and mask) moves by a small homography
WARP_DEG, WARP_SCALE, WARP_SHIFT_PX, WARP_PERSPECTIVE = 2.0, 0.02, 6.0, 2e-5


def to_input(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The model-input contract: BGR uint8 * SCALE + OFFSET, goal channels then current, CHW."""
    pair = normalize_pixels(np.concatenate([goal, current], axis=2), SCALE, OFFSET)
    return np.ascontiguousarray(pair.transpose(2, 0, 1))


def _jitter(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    gain = rng.uniform(*CONTRAST)
    bias = rng.uniform(-BRIGHTNESS, BRIGHTNESS)
    channel = rng.uniform(0.95, 1.05, 3)
    mean = image.mean()
    # The same arithmetic on the 256 possible values, then a per-channel table lookup: the
    # identical result for a fraction of the work on the image.
    levels = np.arange(256, dtype=np.float32)[:, None]                   # [256, 1]
    table = np.clip(((levels - mean) * gain + mean + bias) * channel, 0, 255).astype(np.uint8)  # [256, 3]
    return cv2.LUT(np.ascontiguousarray(image), table.reshape(1, 256, 3))


def _shift(image: np.ndarray, dx: int, dy: int, border: int) -> np.ndarray:
    h, w = image.shape[:2]
    matrix = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_NEAREST, borderMode=border)


def _small_homography(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A 3x3 homography of a robot's pose error seen in the image: a turn, a zoom, a shift, a tilt."""
    h, w = size
    turn = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-WARP_DEG, WARP_DEG),
                                   1 + rng.uniform(-WARP_SCALE, WARP_SCALE))
    matrix = np.vstack([turn, [0, 0, 1]])
    matrix[:2, 2] += rng.uniform(-WARP_SHIFT_PX, WARP_SHIFT_PX, 2)
    matrix[2, :2] = rng.uniform(-WARP_PERSPECTIVE, WARP_PERSPECTIVE, 2)
    return matrix


def robot_nuisance(rng: np.random.Generator, goal, current, mask, warp: bool = True):
    """--augment robot: sometimes one photo twice with nothing changed (the false-alarm floor),
    sometimes (``warp``) the current photo and its label moved by a small homography (a robot's pose
    error: where the label is in the current photo's frame, it moves with it; the paper profile's
    label also marks the goal's pixels in the goal's frame, and is not warped)."""
    if rng.random() < IDENTICAL_SHARE:
        photo = goal if rng.random() < 0.5 else current
        return photo, photo.copy(), np.zeros_like(mask)
    if rng.random() < WARP_SHARE and warp:
        h, w = mask.shape
        matrix = _small_homography(rng, (h, w))
        current = cv2.warpPerspective(current, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        mask = cv2.warpPerspective(mask.astype(np.uint8), matrix, (w, h), flags=cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT).astype(bool)
    return goal, current, mask


def augment(rng: np.random.Generator, goal, current, mask):
    """Photometric jitter (each image its own), then one shift and maybe a horizontal flip for all
    three."""
    goal, current = _jitter(rng, goal), _jitter(rng, current)
    dx, dy = (int(v) for v in rng.integers(-MAX_SHIFT_PX, MAX_SHIFT_PX + 1, 2))
    goal = _shift(goal, dx, dy, cv2.BORDER_REFLECT)
    current = _shift(current, dx, dy, cv2.BORDER_REFLECT)
    mask = _shift(mask.astype(np.uint8), dx, dy, cv2.BORDER_CONSTANT).astype(bool)
    if rng.random() < 0.5:
        goal, current, mask = goal[:, ::-1], current[:, ::-1], mask[:, ::-1]
    return goal, current, mask


def homography_to_goal(goal: np.ndarray, current: np.ndarray) -> np.ndarray | None:
    """The homography ``detect(align=True)`` would register the current to the goal with, None where it would
    detect the pair unaligned."""
    alignment = registration.register(registration.goal_view(goal), current)
    return alignment.homography if alignment.aligned else None


def into_goal_frame(goal, current, mask, homography: np.ndarray):
    """The current and its mask in the goal's frame, as ``detect(align=True)`` shows the pair to
    the network (the goal's pixels where the current does not reach, where the mask is then empty)."""
    h, w = mask.shape
    current = registration.warp_into_goal(current, goal, homography)
    mask = cv2.warpPerspective(mask.astype(np.uint8), homography, (w, h), flags=cv2.INTER_NEAREST,
                               borderValue=0).astype(bool)
    return goal, current, mask


def resize(goal, current, mask, size: int):
    """Images by pixel-area averaging, the mask by nearest neighbour (it stays a set of labels)."""
    if goal.shape[:2] == (size, size):
        return goal, current, mask
    area = lambda image: cv2.resize(np.ascontiguousarray(image), (size, size), interpolation=cv2.INTER_AREA)  # noqa: E731
    mask = cv2.resize(np.ascontiguousarray(mask, dtype=np.uint8), (size, size), interpolation=cv2.INTER_NEAREST).astype(bool)
    return area(goal), area(current), mask


class RTDDataset(Dataset):
    """One split folder. ``augment`` turns on the training augmentations, drawn from
    (seed, epoch, index) so a run is repeatable; call ``set_epoch`` to vary them. ``size``
    resizes every sample to size x size (after augmenting) for training at another size."""

    def __init__(self, split_dir: str | Path, augment: bool = False, seed: int = 0, size: int | None = None,
                 nuisance: bool = False, align: bool = False, label_in_current_frame: bool = False):
        self.split_dir = Path(split_dir)
        self.names = sample_names(self.split_dir)
        self.augment = augment
        self.nuisance = nuisance   # with augment: robot_nuisance before the paper's augmentations
        self.align = align         # each current registered to its goal first (homography_to_goal)
        # the mask drawn in the current's frame (the robot profile): it may move with the current photo
        self.label_in_current_frame = label_in_current_frame
        self.homographies: dict[int, np.ndarray | None] = {}   # by index: registration is the costly part
        self.seed = seed
        self.size = size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        goal, current, mask = load_sample(self.split_dir, self.names[index])
        if self.align:
            if index not in self.homographies:
                self.homographies[index] = homography_to_goal(goal, current)
            if self.homographies[index] is not None:
                goal, current, mask = into_goal_frame(goal, current, mask, self.homographies[index])
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            if self.nuisance:   # its own stream: the paper augmentations draw as they always did
                nuisance_rng = np.random.default_rng([self.seed, self.epoch, index, 1])
                goal, current, mask = robot_nuisance(nuisance_rng, goal, current, mask,
                                                     warp=self.label_in_current_frame)
            goal, current, mask = augment(rng, goal, current, mask)
        if self.size is not None:
            goal, current, mask = resize(goal, current, mask, self.size)
        x = torch.from_numpy(to_input(goal, current))
        y = torch.from_numpy(np.ascontiguousarray(mask).astype(np.int64))
        return x, y
