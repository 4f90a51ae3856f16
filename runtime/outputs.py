"""Saving a detection: mask, overlay, probabilities, report.

Every file is encoded in memory first and then written with ``rtd_edge.files.outputs``, so a
failure leaves any existing file at that path as it was and never half a file.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from rtd_edge.files.outputs import encode_png, save_image, write_output
from rtd_edge.runtime.detector import DetectionResult

# Each region is tinted and outlined in one of two colours, a bright and a dark one far apart in hue: the one
# farther (in CIE Lab) from the scene under the region, so that it stands out on red, orange, white or black alike;
# a dark rim around every outline and label keeps them apart from the scene whichever is taken.
REGION_BGR = ((0, 255, 255), (255, 64, 0))   # yellow, blue
RIM_BGR = (0, 0, 0)
TINT_ALPHA = 0.35
FONT = cv2.FONT_HERSHEY_SIMPLEX
MIN_FONT_SCALE = 0.4
LEGEND = "N p: region N (largest first), mean change probability p"


def save_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """One-channel 8-bit PNG: 255 where something was moved, 0 elsewhere."""
    write_output(path, mask_png(mask, path))


def mask_png(mask: np.ndarray, name: str | os.PathLike = "mask") -> bytes:
    """The mask's PNG bytes (what ``save_mask`` writes; ``rtd-edge infer ... -o -`` sends them to stdout)."""
    return encode_png(mask.astype(bool).astype(np.uint8) * 255, name)


def render_overlay(image: np.ndarray, result: DetectionResult) -> np.ndarray:
    """The current image (BGR uint8) with each region tinted and outlined in the colour that stands out from the
    scene under it, labelled with its number and mean probability, and a legend line saying so."""
    if image.shape[:2] != result.mask.shape:
        raise ValueError(f"image is {image.shape[:2]} but the mask is {result.mask.shape}")
    overlay = image.copy()
    style = LabelStyle.for_image(image.shape[:2])
    boxes = [region.bbox for region in result.regions]
    colours = [contrasting_colour(image, result.mask, box) for box in boxes]
    for (x, y, w, h), colour in zip(boxes, colours):
        inside = result.mask[y:y + h, x:x + w].astype(bool)
        patch = overlay[y:y + h, x:x + w]
        patch[inside] = cv2.addWeighted(patch, 1.0 - TINT_ALPHA, np.full_like(patch, colour), TINT_ALPHA, 0.0)[inside]
        contours, _ = cv2.findContours(inside.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                       offset=(x, y))
        cv2.drawContours(overlay, contours, -1, RIM_BGR, style.thickness + 2)
        cv2.drawContours(overlay, contours, -1, colour, style.thickness)
    legend = _draw_legend(overlay, style) if boxes else []
    texts = [region_label(number, region) for number, region in enumerate(result.regions, start=1)]
    sizes = [style.label_size(text) for text in texts]
    for text, corner, colour in zip(texts, place_labels(boxes, sizes, image.shape[:2], taken=legend), colours):
        _draw_label(overlay, text, corner, style, colour)
    return overlay


def contrasting_colour(image: np.ndarray, mask: np.ndarray, box: "Rect") -> tuple[int, int, int]:
    """Of REGION_BGR, the colour farther in CIE Lab from the scene's mean colour under the region's pixels in
    ``box``."""
    x, y, w, h = box
    under = image[y:y + h, x:x + w][mask[y:y + h, x:x + w].astype(bool)]
    scene = (under.mean(axis=0) if len(under) else image[y:y + h, x:x + w].reshape(-1, 3).mean(axis=0))
    lab = cv2.cvtColor(np.array([[scene], *([c] for c in REGION_BGR)], np.float32) / 255.0, cv2.COLOR_BGR2LAB)
    distances = [float(np.linalg.norm(lab[0, 0] - lab[i, 0])) for i in range(1, len(REGION_BGR) + 1)]
    return REGION_BGR[int(np.argmax(distances))]


Rect = tuple[int, int, int, int]   # x, y, width, height


def place_labels(boxes: list[Rect], sizes: list[tuple[int, int]], shape: tuple[int, int],
                 taken: list[Rect] = ()) -> list[tuple[int, int]]:
    """The top-left corner of each box's label: inside the image, over no other label (nor ``taken``: the legend)
    and off its own box.

    Tried in turn, largest region first: above the box's left end, below it, above and below its
    right end, then stacked further above and below; the first spot that collides with nothing
    placed so far wins (where none is free, the first that fits the image).
    """
    height, width = shape
    placed: list[Rect] = list(taken)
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
        # About 1 pixel of line per 256 of the shorter side, so outlines stay visible on large images; digits
        # about 1/18 of the shorter side tall (14 px at 256), never below a scale still legible (~9 px tall).
        short_side = min(shape)
        return cls(thickness=max(1, round(short_side / 256)), font_scale=max(MIN_FONT_SCALE, short_side / 400))


def _text_colour(background: tuple[int, int, int]) -> tuple[int, int, int]:
    """Black on a bright label, white on a dark one."""
    blue, green, red = background
    return (0, 0, 0) if 0.114 * blue + 0.587 * green + 0.299 * red > 128 else (255, 255, 255)


def _draw_label(overlay: np.ndarray, text: str, corner: tuple[int, int], style: LabelStyle,
                colour: tuple[int, int, int]) -> None:
    """``text`` on a filled box of ``colour`` in a dark rim, whose top-left corner is ``corner`` (see place_labels)."""
    (_, text_h), _ = cv2.getTextSize(text, FONT, style.font_scale, style.thickness)
    label_w, label_h = style.label_size(text)
    x, top = corner
    cv2.rectangle(overlay, (x, top), (x + label_w - 1, top + label_h - 1), RIM_BGR, cv2.FILLED)
    cv2.rectangle(overlay, (x + 1, top + 1), (x + label_w - 2, top + label_h - 2), colour, cv2.FILLED)
    cv2.putText(overlay, text, (x + 1, top + text_h + 1), FONT, style.font_scale, _text_colour(colour),
                style.thickness, cv2.LINE_AA)


def _draw_legend(overlay: np.ndarray, style: LabelStyle) -> list[Rect]:
    """LEGEND in white on black along the image's bottom left, at the labels' scale or smaller to fit the width;
    the rectangle it covers (none where even MIN_FONT_SCALE / 2 does not fit)."""
    height, width = overlay.shape[:2]
    (text_w, _), _ = cv2.getTextSize(LEGEND, FONT, style.font_scale, 1)
    scale = min(style.font_scale, style.font_scale * (width - 4) / text_w)
    if scale < MIN_FONT_SCALE / 2:
        return []
    (text_w, text_h), baseline = cv2.getTextSize(LEGEND, FONT, scale, 1)
    box = (0, height - text_h - baseline - 4, text_w + 4, text_h + baseline + 4)
    cv2.rectangle(overlay, box[:2], (box[2] - 1, height - 1), RIM_BGR, cv2.FILLED)
    cv2.putText(overlay, LEGEND, (2, height - baseline - 2), FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return [box]


def save_overlay(path: str | os.PathLike, image: np.ndarray, result: DetectionResult) -> None:
    save_image(path, render_overlay(image, result))


def save_probability(path: str | os.PathLike, probability: np.ndarray) -> None:
    """float32 change probabilities at the model's resolution, as a .npy file."""
    buffer = io.BytesIO()
    np.save(buffer, probability.astype(np.float32, copy=False), allow_pickle=False)
    write_output(path, buffer.getvalue())


def run_report(model: str, threshold: float | None, min_area: int, min_difference: float) -> dict:
    """What ``infer --json`` and the ROS node's change_regions say of the run (docs/infer-json.md): the model file,
    its name, the decision (threshold: null on argmax), the smallest region kept and the least difference a
    region kept shows."""
    from rtd_edge.model.files import model_label

    return {"model": model, "model_name": model_label(model),
            "decision": "argmax" if threshold is None else "threshold", "threshold": threshold, "min_area": min_area,
            "min_difference": min_difference}


def save_report(path: str | os.PathLike, result: DetectionResult, **extra) -> None:
    """JSON of the regions and timings; ``extra`` items (e.g. the input paths) are added on top."""
    write_output(path, (json.dumps({**extra, **result.to_dict()}, indent=2) + "\n").encode("utf-8"))
