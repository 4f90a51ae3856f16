"""The paper's metrics against scikit-learn, which the released code uses."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.metrics import f1_score, jaccard_score, precision_score, recall_score

from rtd_edge.evaluation.metrics import Metrics, change_scores, sample_f1, sample_iou


def sklearn_per_sample(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample IoU (the paper's rule: 0 when intersection or union is 0) and macro F1, via sklearn."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn warns on the undefined cases it scores 0
        iou = [jaccard_score(t.ravel(), p.ravel(), zero_division=0) for p, t in zip(pred, true)]
        f1 = [f1_score(t.ravel().astype(int), p.ravel().astype(int), average="macro") for p, t in zip(pred, true)]
    return np.array(iou), np.array(f1)


def sklearn_pooled(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, float]:
    y_true, y_pred = true.ravel().astype(int), pred.ravel().astype(int)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return (precision_score(y_true, y_pred, zero_division=0), recall_score(y_true, y_pred, zero_division=0),
                f1_score(y_true, y_pred, zero_division=0))


def random_batch(rng: np.random.Generator, n: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks of random density per sample, with an all-0, an all-1 and a one-sided sample mixed in."""
    pred = rng.random((n, h, w)) < rng.random((n, 1, 1))
    true = rng.random((n, h, w)) < rng.random((n, 1, 1)) ** 3  # often sparse, as rearranged objects are
    pred[0], true[0] = False, False
    pred[1], true[1] = True, True
    pred[2], true[2] = False, True
    pred[3], true[3] = True, False
    return pred.astype(np.int64), true.astype(np.uint8)


@pytest.mark.parametrize("seed", range(20))
def test_per_sample_scores_equal_sklearn(seed):
    rng = np.random.default_rng(seed)
    pred, true = random_batch(rng, 12, *rng.integers(1, 9, size=2))
    iou, f1 = sklearn_per_sample(pred, true)
    np.testing.assert_allclose(sample_iou(pred, true), iou, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sample_f1(pred, true), f1, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_pooled_change_scores_equal_sklearn(seed):
    rng = np.random.default_rng(100 + seed)
    pred, true = random_batch(rng, 8, 16, 16)
    np.testing.assert_allclose(change_scores(pred, true), sklearn_pooled(pred, true), rtol=0, atol=1e-12)


@pytest.mark.parametrize("pred, true, iou, f1", [
    # Both empty: no intersection, so IoU 0; only the background occurs, and it is perfect.
    ([[0, 0], [0, 0]], [[0, 0], [0, 0]], 0.0, 1.0),
    # Both full: only the change class occurs.
    ([[1, 1], [1, 1]], [[1, 1], [1, 1]], 1.0, 1.0),
    # Empty prediction of a non-empty truth: background F1 2*3/(2*3+1) = 6/7, change 0.
    ([[0, 0], [0, 0]], [[1, 0], [0, 0]], 0.0, 3 / 7),
    # Everything predicted on an empty truth: neither class has a true positive.
    ([[1, 1], [1, 1]], [[0, 0], [0, 0]], 0.0, 0.0),
    # One of two changed pixels found, no false alarm: IoU 1/2, change F1 2/3, background F1 4/5.
    ([[1, 0], [0, 0]], [[1, 1], [0, 0]], 0.5, (2 / 3 + 4 / 5) / 2),
])
def test_edge_cases(pred, true, iou, f1):
    pred, true = np.array(pred), np.array(true)
    assert sample_iou(pred, true).tolist() == pytest.approx([iou])
    assert sample_f1(pred, true).tolist() == pytest.approx([f1])
    assert sample_f1(pred, true)[0] == pytest.approx(sklearn_per_sample(pred[None], true[None])[1][0])


def test_pooled_scores_are_zero_where_undefined():
    empty = np.zeros((2, 4, 4), bool)
    assert change_scores(empty, empty) == (0.0, 0.0, 0.0)
    truth = empty.copy()
    truth[0, 0, 0] = True
    assert change_scores(empty, truth) == (0.0, 0.0, 0.0)  # nothing predicted: precision 0 by convention
    assert change_scores(truth, truth) == (1.0, 1.0, 1.0)


def test_streaming_equals_one_batch_and_is_in_percent():
    rng = np.random.default_rng(7)
    pred, true = random_batch(rng, 10, 12, 12)
    metrics = Metrics()
    for batch in (slice(0, 3), slice(3, 4), slice(4, 9), slice(9, 10)):  # uneven, some of one sample
        metrics.update(pred[batch], true[batch])
    result = metrics.result()
    iou, f1 = sklearn_per_sample(pred, true)
    precision, recall, change_f1 = sklearn_pooled(pred, true)
    assert metrics.count == 10
    assert result["miou"] == pytest.approx(100 * iou.mean())
    assert result["f1"] == pytest.approx(100 * f1.mean())
    assert result["precision"] == pytest.approx(100 * precision)
    assert result["recall"] == pytest.approx(100 * recall)
    assert result["change_f1"] == pytest.approx(100 * change_f1)
    np.testing.assert_allclose(result["iou_per_sample"], 100 * iou)
    assert result["iou_per_sample"].mean() == pytest.approx(result["miou"])


def test_a_single_map_is_one_sample_and_bool_is_accepted():
    pred = np.eye(5, dtype=bool)
    true = np.eye(5, dtype=np.uint8)
    assert sample_iou(pred, true).tolist() == [1.0]
    assert sample_iou(pred[None], true[None]).tolist() == [1.0]


@pytest.mark.parametrize("pred, true, problem", [
    (np.zeros((2, 4, 4)), np.zeros((2, 4, 5)), "differ in shape"),
    (np.zeros((2, 4, 4)), np.full((2, 4, 4), 255), "truth must hold only 0 and 1"),
    (np.full((2, 4, 4), 2), np.zeros((2, 4, 4)), "prediction must hold only 0 and 1"),
    (np.zeros((4,)), np.zeros((4,)), "expected non-empty"),
    (np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), "expected non-empty"),
])
def test_bad_inputs_are_refused(pred, true, problem):
    with pytest.raises(ValueError, match=problem):
        sample_iou(pred, true)


def test_result_without_samples_is_an_error():
    with pytest.raises(ValueError, match="no samples"):
        Metrics().result()
