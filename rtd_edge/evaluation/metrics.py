"""The paper's metrics, computed as its released code computes them (numpy only, no torch).

Inputs are binary label maps of one sample [H, W] or a batch [N, H, W]: the prediction is
the argmax map (1 = changed) or a bool mask, the truth the dataset's 0/1 mask.

- IoU per sample on the change class; a sample whose intersection or union is 0 scores 0
  (so a correctly empty prediction on an empty truth scores 0, as in the paper's code).
  mIoU = mean over samples.
- F1 per sample = ``sklearn.metrics.f1_score(true.ravel(), pred.ravel(), average="macro")``:
  the mean of the two classes' F1 over the classes that occur in the truth or the prediction
  (sklearn >= 1.3 drops a label absent from both), a class's F1 being 2 TP / (2 TP + FP + FN).
  The table's F1 is the mean over samples.
- Change-class precision, recall and F1 pooled over all pixels of all samples, 0 where
  undefined (sklearn's ``zero_division`` default).
"""

from __future__ import annotations

import numpy as np


def _as_batch(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both as bool [N, H, W] (True = changed), after checking they are binary and alike."""
    pred, true = np.asarray(pred), np.asarray(true)
    if pred.shape != true.shape:
        raise ValueError(f"prediction {pred.shape} and truth {true.shape} differ in shape")
    if pred.ndim == 2:
        pred, true = pred[None], true[None]
    if pred.ndim != 3 or pred.size == 0:
        raise ValueError(f"expected non-empty [H, W] or [N, H, W] label maps, got shape {pred.shape}")
    for name, labels in (("prediction", pred), ("truth", true)):
        if labels.dtype != bool and not np.isin(labels, (0, 1)).all():
            raise ValueError(f"{name} must hold only 0 and 1 (binarise a 0/255 mask first)")
    return pred.astype(bool, copy=False), true.astype(bool, copy=False)


def _counts(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample change-class TP, FP, FN and pixel count, int64 [N]."""
    tp = np.count_nonzero(pred & true, axis=(1, 2))
    predicted = np.count_nonzero(pred, axis=(1, 2))
    actual = np.count_nonzero(true, axis=(1, 2))
    pixels = np.full(len(pred), pred.shape[1] * pred.shape[2])
    return tp, predicted - tp, actual - tp, pixels


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """numerator / denominator, 0 where the denominator is 0."""
    numerator, denominator = np.asarray(numerator, float), np.asarray(denominator, float)
    return np.divide(numerator, denominator, out=np.zeros_like(numerator), where=denominator > 0)


def _sample_iou(tp, fp, fn) -> np.ndarray:
    union = tp + fp + fn
    return np.where(tp > 0, _ratio(tp, union), 0.0)


def _sample_f1(tp, fp, fn, pixels) -> np.ndarray:
    tn = pixels - tp - fp - fn
    # Class "changed": 2 TP / (2 TP + FP + FN); class "background": the same with the roles swapped.
    denominators = np.stack([2 * tp + fp + fn, 2 * tn + fp + fn])
    f1 = _ratio(2 * np.stack([tp, tn]), denominators)
    present = denominators > 0  # the class occurs in the truth or the prediction
    return (f1 * present).sum(axis=0) / present.sum(axis=0)


def sample_iou(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Change-class IoU of each sample, float64 [N] in [0, 1]."""
    tp, fp, fn, _ = _counts(*_as_batch(pred, true))
    return _sample_iou(tp, fp, fn)


def sample_f1(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Macro F1 over both classes of each sample, float64 [N] in [0, 1], as sklearn computes it."""
    return _sample_f1(*_counts(*_as_batch(pred, true)))


def change_scores(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, float]:
    """Change-class (precision, recall, F1) over all pixels of all samples, in [0, 1]."""
    tp, fp, fn, _ = (int(c.sum()) for c in _counts(*_as_batch(pred, true)))
    return _pooled(tp, fp, fn)


def _pooled(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    return float(_ratio(tp, tp + fp)), float(_ratio(tp, tp + fn)), float(_ratio(2 * tp, 2 * tp + fp + fn))


class Metrics:
    """Streaming evaluation: ``update`` with each batch, ``result`` at the end.

    Memory is two floats per sample and three pixel counts, whatever the dataset's size.
    """

    def __init__(self) -> None:
        self._iou: list[np.ndarray] = []
        self._f1: list[np.ndarray] = []
        self._tp = self._fp = self._fn = 0

    def update(self, pred: np.ndarray, true: np.ndarray) -> None:
        tp, fp, fn, pixels = _counts(*_as_batch(pred, true))
        self._iou.append(_sample_iou(tp, fp, fn))
        self._f1.append(_sample_f1(tp, fp, fn, pixels))
        self._tp += int(tp.sum())
        self._fp += int(fp.sum())
        self._fn += int(fn.sum())

    @property
    def count(self) -> int:
        return sum(len(batch) for batch in self._iou)

    def result(self) -> dict:
        """Every value in percent: miou, f1 (mean per-sample macro F1), pooled change-class
        precision, recall and change_f1, and iou_per_sample (float64 [N])."""
        if not self._iou:
            raise ValueError("no samples: call update() first")
        iou = np.concatenate(self._iou)
        precision, recall, change_f1 = _pooled(self._tp, self._fp, self._fn)
        return {
            "miou": 100.0 * float(iou.mean()),
            "f1": 100.0 * float(np.concatenate(self._f1).mean()),
            "precision": 100.0 * precision,
            "recall": 100.0 * recall,
            "change_f1": 100.0 * change_f1,
            "iou_per_sample": 100.0 * iou,
        }
