"""Saving a detection: mask, overlay, probabilities, report.

Every file is encoded in memory first and then written with ``rtd_edge.output_files``, so a
failure leaves any existing file at that path as it was and never half a file.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from rtd_edge.output_files import encode_png, save_image, write_output
from rtd_edge.runtime.detector import DetectionResult

TINT_BGR = (0, 0, 255)  # red over what was moved
BOX_BGR = (0, 255, 0)
TINT_ALPHA = 0.5
LABEL_BGR = (0, 0, 0)  # black digits on the box colour
FONT = cv2.FONT_HERSHEY_SIMPLEX
MIN_FONT_SCALE = 0.4


def save_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """One-channel 8-bit PNG: 255 where something was moved, 0 elsewhere."""
    write_output(path, mask_png(mask, path))


def mask_png(mask: np.ndarray, name: str | os.PathLike = "mask") -> bytes:
    """The mask's PNG bytes (what ``save_mask`` writes; ``rtd-edge infer ... -o -`` sends them to stdout)."""
    return encode_png(mask.astype(bool).astype(np.uint8) * 255, name)


def render_overlay(image: np.ndarray, result: DetectionResult) -> np.ndarray:
    """The current image (BGR uint8) with the mask tinted on it, a box around each region and its label."""
    if image.shape[:2] != result.mask.shape:
        raise ValueError(f"image is {image.shape[:2]} but the mask is {result.mask.shape}")
    tinted = cv2.addWeighted(image, 1.0 - TINT_ALPHA, np.full_like(image, TINT_BGR), TINT_ALPHA, 0.0)
    overlay = np.where(result.mask[:, :, None], tinted, image)
    style = LabelStyle.for_image(image.shape[:2])
    boxes = [region.bbox for region in result.regions]
    texts = [region_label(number, region) for number, region in enumerate(result.regions, start=1)]
    for x, y, w, h in boxes:
        cv2.rectangle(overlay, (x, y), (x + w - 1, y + h - 1), BOX_BGR, style.thickness)
    sizes = [style.label_size(text) for text in texts]
    for text, (x, top) in zip(texts, place_labels(boxes, sizes, image.shape[:2])):
        _draw_label(overlay, text, (x, top), style)
    return overlay


Rect = tuple[int, int, int, int]   # x, y, width, height


def place_labels(boxes: list[Rect], sizes: list[tuple[int, int]], shape: tuple[int, int]) -> list[tuple[int, int]]:
    """The top-left corner of each box's label: inside the image, over no other label and off its own box.

    Tried in turn, largest region first: above the box's left end, below it, above and below its
    right end, then stacked further above and below; the first spot that collides with nothing
    placed so far wins (where none is free, the first that fits the image).
    """
    height, width = shape
    placed: list[Rect] = []
    corners = []
    for (x, y, w, h), (label_w, label_h) in zip(boxes, sizes):
        spots = [(x, y - label_h), (x, y + h), (x + w - label_w, y - label_h), (x + w - label_w, y + h)]
        spots += [(x, y - label_h * k) for k in range(2, 6)] + [(x, y + h + label_h * (k - 1)) for k in range(2, 6)]
        inside = [(min(max(sx, 0), max(width - label_w, 0)), min(max(sy, 0), max(height - label_h, 0)))
                  for sx, sy in spots]
        free = [c for c in inside if not any(_overlap((*c, label_w, label_h), r) for r in placed)]
        clear = [c for c in free if not _overlap((*c, label_w, label_h), (x, y, w, h))]
        corner = (clear or free or inside)[0]
        placed.append((*corner, label_w, label_h))
        corners.append(corner)
    return corners


def _overlap(a: Rect, b: Rect) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


def region_label(number: int, region) -> str:
    """What the overlay writes at a region's box: its number in the regions list and its mean probability."""
    return f"{number} {region.mean_probability:.2f}"


@dataclass(frozen=True)
class LabelStyle:
    """Box line width and label font scale for an image of a given size."""

    thickness: int
    font_scale: float

    def label_size(self, text: str) -> tuple[int, int]:
        """(width, height) of ``text``'s filled label box, in pixels."""
        (text_w, text_h), baseline = cv2.getTextSize(text, FONT, self.font_scale, self.thickness)
        return text_w + 3, text_h + baseline + 2

    @classmethod
    def for_image(cls, shape: tuple[int, int]) -> "LabelStyle":
        # About 1 pixel of line per 256 of the shorter side, so boxes stay visible on large images;
        # the font grows with it but never below a scale whose digits are still legible (~9 px tall).
        short_side = min(shape)
        return cls(thickness=max(1, round(short_side / 256)), font_scale=max(MIN_FONT_SCALE, short_side / 640))


def _draw_label(overlay: np.ndarray, text: str, corner: tuple[int, int], style: LabelStyle) -> None:
    """``text`` on a filled box whose top-left corner is ``corner`` (see place_labels)."""
    (_, text_h), _ = cv2.getTextSize(text, FONT, style.font_scale, style.thickness)
    label_w, label_h = style.label_size(text)
    x, top = corner
    cv2.rectangle(overlay, (x, top), (x + label_w - 1, top + label_h - 1), BOX_BGR, cv2.FILLED)
    cv2.putText(overlay, text, (x + 1, top + text_h + 1), FONT, style.font_scale, LABEL_BGR, style.thickness,
                cv2.LINE_AA)


def save_overlay(path: str | os.PathLike, image: np.ndarray, result: DetectionResult) -> None:
    save_image(path, render_overlay(image, result))


def save_probability(path: str | os.PathLike, probability: np.ndarray) -> None:
    """float32 change probabilities at the model's resolution, as a .npy file."""
    buffer = io.BytesIO()
    np.save(buffer, probability.astype(np.float32, copy=False), allow_pickle=False)
    write_output(path, buffer.getvalue())


def run_report(model: str, threshold: float | None, min_area: int) -> dict:
    """What ``infer --json`` and the ROS node's change_regions say of the run (docs/infer-json.md): the model file,
    its name, the decision (threshold: null on argmax) and the smallest region kept."""
    from rtd_edge.model_files import model_label

    return {"model": model, "model_name": model_label(model),
            "decision": "argmax" if threshold is None else "threshold", "threshold": threshold, "min_area": min_area}


def save_report(path: str | os.PathLike, result: DetectionResult, **extra) -> None:
    """JSON of the regions and timings; ``extra`` items (e.g. the input paths) are added on top."""
    write_output(path, (json.dumps({**extra, **result.to_dict()}, indent=2) + "\n").encode("utf-8"))
