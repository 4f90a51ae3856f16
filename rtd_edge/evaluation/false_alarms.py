"""False alarms: what a detector marks where nothing was moved.

The paper's mIoU scores a pair whose truth is empty 0 whatever is predicted (``rtd_edge.evaluation.metrics``), so it
cannot tell a model that stays silent on an unchanged room from one that marks half of it; a robot that
acts on every region needs that told. A *region* here is an 8-connected component of the predicted mask
of at least ``min_area`` pixels, as ``runtime/regions.py`` finds them for ``infer --min-area``: smaller
ones are specks that a robot running ``--min-area`` never sees. Changed fractions are of the mask itself,
specks included (the mask the mIoU is computed on).

- ``FalseAlarms``: on no-change pairs (an empty truth mask), the share with any region and the mean
  changed fraction; on changed pairs, the regions that touch no target pixel.
- ``IdenticalPairs``: an image against itself, where any region is a false alarm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

# numpy and OpenCV are imported on first use: eval's parser reads DEFAULT_MIN_AREA, and every command's
# parser loads without them (rtd_edge/cli/__init__.py).
if TYPE_CHECKING:
    import numpy as np

DEFAULT_MIN_AREA = 100   # pixels: a region that counts as a false alarm (eval --min-area); specks below it


def _regions(pred: np.ndarray, min_area: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(labels, areas, large): ``region_areas`` of ``pred`` and which labels are regions of >= min_area."""
    from rtd_edge.runtime.regions import region_areas

    labels, areas = region_areas(pred)
    large = areas >= min_area
    large[0] = False   # the background
    return labels, areas, large


def _percent(numerator: float, denominator: int) -> float | None:
    """100 * numerator / denominator, rounded; None where there is nothing to divide by."""
    return round(100.0 * numerator / denominator, 3) if denominator else None


class FalseAlarms:
    """Streaming: ``update`` with each sample's bool prediction and truth (H x W), ``result`` at the end."""

    def __init__(self, min_area: int = DEFAULT_MIN_AREA) -> None:
        self.min_area = min_area
        self.no_change_pairs = self.no_change_with_region = 0
        self.no_change_changed = 0.0        # sum of the no-change pairs' changed fractions
        self.changed_pairs = self.off_target_regions = 0

    def update(self, pred: np.ndarray, true: np.ndarray) -> None:
        import numpy as np

        labels, _, large = _regions(pred, self.min_area)
        if not true.any():
            self.no_change_pairs += 1
            self.no_change_with_region += int(large.any())
            self.no_change_changed += float(pred.mean())
            return
        touches = np.bincount(labels[true], minlength=len(large)) > 0
        self.changed_pairs += 1
        self.off_target_regions += int((large & ~touches).sum())

    def result(self) -> dict:
        """Counts, and percentages of pairs and pixels; None for a block without pairs."""
        n, m = self.no_change_pairs, self.changed_pairs
        return {
            "min_area": self.min_area,
            "no_change": {"pairs": n, "with_region": self.no_change_with_region,
                          "with_region_percent": _percent(self.no_change_with_region, n),
                          "mean_changed_percent": _percent(self.no_change_changed, n)},
            "changed": {"pairs": m, "off_target_regions": self.off_target_regions,
                        "off_target_per_pair": round(self.off_target_regions / m, 3) if m else None},
        }


class IdenticalPairs:
    """Streaming over pairs of an image with itself: ``update(pred, name)``, ``result`` at the end."""

    def __init__(self, min_area: int = DEFAULT_MIN_AREA) -> None:
        self.min_area = min_area
        self.pairs = self.with_region = 0
        self.changed = 0.0
        self.largest, self.largest_in = 0, None

    def update(self, pred: np.ndarray, name: str) -> None:
        _, areas, large = _regions(pred, self.min_area)
        self.pairs += 1
        self.with_region += int(large.any())
        self.changed += float(pred.mean())
        largest = int(areas[1:].max(initial=0))
        if largest > self.largest:
            self.largest, self.largest_in = largest, name

    def result(self) -> dict:
        """``largest_region_px``: the largest region of any size (0: nothing marked on any pair), and where."""
        return {"min_area": self.min_area, "pairs": self.pairs, "with_region": self.with_region,
                "mean_changed_percent": _percent(self.changed, self.pairs),
                "largest_region_px": self.largest, "largest_region_in": self.largest_in}
