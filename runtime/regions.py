"""The moved objects as connected regions of the change mask."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rtd_edge.runtime.images import resize_nearest

# infer's and the ROS node's --min-area default: the smallest target in view in the simulator's test split
# (make-dataset --test 200 --seed 0, generator 1.2.0, 256x256: 288 targets, the smallest 20 pixels at its larger
# place, 1 % under 28). There it drops 58 % of the small model's regions off target (154 to 65) and keeps 99.95 %
# of its pixels on target.
SMALLEST_TARGET_PX = 20

# The default of --min-difference (grey levels, 0-255): a region of the network's mask is kept only where at least
# SMALLEST_TARGET_PX of its pixels (all of them in a smaller region) differ by this much between goal and current, as
# the network saw them (registered, at its input size), after a light blur. A moved object changes what the camera
# sees; identical frames, or frames that differ by sensor noise alone, then give no region whatever the network
# makes of them. Chosen on the valid splits (benchmarks/results.md, "Regions where nothing looks different"): from
# 6 to 24 the changed pairs' mIoU moves by under 0.3 there and no identical pair keeps a region.
MIN_DIFFERENCE = 12.0
_BLUR_REACH = 2   # pixels a 5 x 5 blur reads beside each one


@dataclass(frozen=True)
class Region:
    """One 8-connected component of the mask, in the current image's pixel coordinates."""

    bbox: tuple[int, int, int, int]  # x, y, width, height
    area: int  # pixels
    centroid: tuple[float, float]  # x, y
    mean_probability: float  # mean change probability over the region's pixels

    def to_dict(self) -> dict:
        return {
            "bbox": list(self.bbox),
            "area": self.area,
            "centroid": list(self.centroid),
            "mean_probability": self.mean_probability,
        }


def find_regions(mask: np.ndarray, probability: np.ndarray) -> list[Region]:
    """Regions of ``mask`` (H x W, at image size), largest first; ties keep raster order.

    ``probability`` may be at the model's resolution: it is upsampled with the same
    nearest-neighbour mapping that produced the mask, so each pixel is averaged with the
    probability that decided it.
    """
    count, labels, stats, centroids = _components(mask)
    if count == 1:
        return []
    probability = resize_nearest(probability, mask.shape)
    # the changed pixels only: each region's sum adds the same values in the same (raster) order
    sums = np.bincount(labels[mask], weights=probability[mask], minlength=count)
    regions = [
        Region(
            bbox=(int(x), int(y), int(w), int(h)),
            area=int(area),
            centroid=(float(cx), float(cy)),
            mean_probability=float(total / area),
        )
        # Label 0 is the background.
        for (x, y, w, h, area), (cx, cy), total in zip(stats[1:], centroids[1:], sums[1:])
    ]
    return sorted(regions, key=lambda region: -region.area)


def drop_specks(mask: np.ndarray, min_area: int) -> np.ndarray:
    """``mask`` without its 8-connected regions of fewer than ``min_area`` pixels."""
    if min_area <= 1:
        return mask
    labels, areas = region_areas(mask)
    keep = areas >= min_area
    keep[0] = False  # the background
    return keep[labels]


def drop_alike_regions(mask: np.ndarray, goal: np.ndarray, current: np.ndarray, min_difference: float) -> np.ndarray:
    """``mask`` (H x W) without its 8-connected regions where fewer than SMALLEST_TARGET_PX pixels (fewer than all,
    in a smaller region) differ by ``min_difference`` grey levels or more between ``goal`` and ``current`` (uint8
    H x W x 3, the pixels the network saw): per pixel the largest difference over the channels, after a 5 x 5
    Gaussian blur that takes sensor noise out. A count, not a mean: a large region around a small change stays."""
    if min_difference <= 0 or not mask.any():
        return mask
    labels, areas = region_areas(mask)
    # Only around the mask's bounding box, with the blur's reach beside it: the same values, a fraction of the work.
    x, y, width, height = cv2.boundingRect(mask.view(np.uint8))
    top, left = max(y - _BLUR_REACH, 0), max(x - _BLUR_REACH, 0)
    window = np.s_[top:y + height + _BLUR_REACH, left:x + width + _BLUR_REACH]
    box = np.s_[y - top:y - top + height, x - left:x - left + width]
    difference = cv2.absdiff(*(cv2.GaussianBlur(np.ascontiguousarray(image[window]), (5, 5), 1.0)[box]
                               for image in (goal, current)))
    # the channels' maximum pairwise: numpy's max over the last axis is ten times slower on H x W x 3
    differs = np.maximum(np.maximum(difference[..., 0], difference[..., 1]), difference[..., 2]) >= min_difference
    inside = np.s_[y:y + height, x:x + width]
    counts = np.bincount(labels[inside][mask[inside] & differs], minlength=len(areas))
    keep = counts >= np.minimum(areas, SMALLEST_TARGET_PX)
    if keep[1:].all():   # a real change: every region stays, the mask as it was
        return mask
    keep[0] = False  # the background
    return keep[labels]


def region_areas(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(labels, areas) of the 8-connected regions of ``mask``, as ``find_regions`` and ``drop_specks`` see
    them: labels int32 H x W (0 the background, then raster order), areas[k] region k's pixel count
    (areas[0] the background's)."""
    _, labels, stats, _ = _components(mask)
    return labels, stats[:, cv2.CC_STAT_AREA]


def _components(mask: np.ndarray):
    """(count, labels, stats, centroids) of the 8-connected components of a bool mask, labelled in raster
    order as OpenCV's default does, by its Spaghetti algorithm (the fastest of its seven here:
    benchmarks/results.md); the mask handed over as 0/1 bytes, without a copy where it is contiguous."""
    return cv2.connectedComponentsWithStatsWithAlgorithm(np.ascontiguousarray(mask).view(np.uint8), 8, cv2.CV_32S,
                                                         cv2.CCL_SPAGHETTI)
