"""``rtd-edge eval``'s false alarms on a hand-made split: no-change pairs, regions off target, identical pairs."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge.evaluation.report import evaluate, evaluate_identical, markdown

SIZE = 256
PIXELS = SIZE * SIZE


def block(mask, x, y, side):
    mask[y:y + side, x:x + side] = True
    return mask


def empty():
    return np.zeros((SIZE, SIZE), bool)


class StubDetector:
    """Detector.detect's interface, answering a chosen mask for each current image (none for any other)."""

    def __init__(self):
        self.masks = {}

    def detect(self, goal, current, threshold=None, align=False, min_difference=0):
        return SimpleNamespace(mask=self.masks.get(current.tobytes(), empty()).copy())


def write_split(split_dir, samples, detector, seed=0):
    """SPLIT/{goal,current,mask}/NAME.png: a noisy room; where the truth marks a target, the current is 100
    grey levels brighter (pixel difference finds exactly the truth), elsewhere goal and current are equal."""
    rng = np.random.default_rng(seed)
    for folder in ("goal", "current", "mask"):
        (split_dir / folder).mkdir(parents=True)
    for name, (truth, predicted) in samples.items():
        goal = rng.integers(60, 120, (SIZE, SIZE, 3), dtype=np.uint8)
        current = goal.copy()
        current[truth] += 100
        cv2.imwrite(str(split_dir / "goal" / f"{name}.png"), goal)
        cv2.imwrite(str(split_dir / "current" / f"{name}.png"), current)
        cv2.imwrite(str(split_dir / "mask" / f"{name}.png"), truth.astype(np.uint8) * 255)
        detector.masks[current.tobytes()] = predicted


@pytest.fixture
def hand_made(tmp_path):
    """Three no-change pairs (silent; a 400 px region and a 25 px speck; an 81 px speck only) and two changed
    pairs (the target found, plus a 225 px and a 144 px region off it and a 25 px speck; exactly the target)."""
    detector = StubDetector()
    target_d, target_e = block(empty(), 10, 10, 30), block(empty(), 100, 100, 32)
    samples = {
        "a_quiet": (empty(), empty()),
        "b_marked": (empty(), block(block(empty(), 50, 50, 20), 200, 200, 5)),
        "c_speck": (empty(), block(empty(), 120, 30, 9)),
        "d_changed": (target_d, block(block(block(block(empty(), 12, 12, 30), 150, 150, 15), 60, 200, 12),
                                      230, 20, 5)),
        "e_changed": (target_e, target_e.copy()),
    }
    write_split(tmp_path / "data" / "test", samples, detector)
    return tmp_path / "data", detector


def test_false_alarm_figures_on_a_hand_made_split(hand_made):
    data, detector = hand_made
    ev = evaluate(detector, data, "test", progress=False)
    model = ev.false_alarms["model"]
    assert model["min_area"] == 100
    assert model["no_change"] == {"pairs": 3, "with_region": 1, "with_region_percent": round(100 / 3, 3),
                                  "mean_changed_percent": round(100 * (400 + 25 + 81) / PIXELS / 3, 3)}
    assert model["changed"] == {"pairs": 2, "off_target_regions": 2, "off_target_per_pair": 1.0}
    # pixel difference (no valid split: threshold 30) finds exactly the brightened targets
    diff = ev.false_alarms["pixel_difference"]
    assert diff["no_change"]["with_region"] == 0 and diff["no_change"]["mean_changed_percent"] == 0
    assert diff["changed"]["off_target_regions"] == 0
    # no-change pairs score IoU 0 whatever is predicted: the error analysis leaves them out
    assert ev.errors()["failed_samples"] == 0
    assert ev.to_dict()["false_alarms"] == ev.false_alarms


def test_min_area_decides_what_counts_as_a_region(hand_made):
    data, detector = hand_made
    alarms = evaluate(detector, data, "test", progress=False, min_area=20)
    model = alarms.false_alarms["model"]
    assert model["no_change"]["with_region"] == 2                # the 81 px speck counts now
    assert model["changed"]["off_target_regions"] == 3           # and so does the 25 px one


def test_identical_pairs(hand_made):
    data, detector = hand_made
    identical = evaluate_identical(detector, data / "test", progress=False)
    # The stub marks nothing on the changed pairs' goals; a no-change pair's goal is its current.
    assert identical == {"min_area": 100, "pairs": 10, "with_region": 4,
                         "mean_changed_percent": round(100 * (2 * 425 + 2 * 81 + 900 + 225 + 144 + 25 + 1024)
                                                       / PIXELS / 10, 3),
                         "largest_region_px": 1024, "largest_region_in": "e_changed current"}


def test_a_split_without_no_change_pairs_says_so(tmp_path):
    detector = StubDetector()
    target = block(empty(), 40, 40, 20)
    write_split(tmp_path / "data" / "test", {"only": (target, target.copy())}, detector)
    ev = evaluate(detector, tmp_path / "data", "test", progress=False)
    assert ev.false_alarms["model"]["no_change"] == {"pairs": 0, "with_region": 0, "with_region_percent": None,
                                                     "mean_changed_percent": None}
    report = markdown(ev, "stub")
    assert "No no-change pairs in this split" in report and "## False alarms: regions of at least 100" in report


def test_eval_cli_writes_false_alarms_and_identical(toy_dataset, tiny_model, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), "--json", str(out),
                              "--min-area", "50", "--identical"]) == 0
    report = json.loads(out.read_text())
    assert report["false_alarms"]["model"]["min_area"] == 50
    assert report["false_alarms"]["model"]["changed"]["pairs"] == report["samples"]
    assert report["identical"]["pairs"] == 2 * report["samples"] and report["identical"]["min_area"] == 50
    assert report["min_difference"] == 12 and report["align"] is False
    printed = capsys.readouterr().out
    assert "## Identical pairs" in printed and "No no-change pairs" in printed


@pytest.mark.parametrize("option, value", [("--min-area", "-1"), ("--min-difference", "300")])
def test_eval_refuses_a_setting_out_of_range(toy_dataset, tiny_model, capsys, option, value):
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), option, value]) == 2
    assert option[2:].replace("-", "_") in capsys.readouterr().err


def test_miou_over_changed_pairs_leaves_the_no_change_pairs_out(hand_made):
    data, detector = hand_made
    ev = evaluate(detector, data, "test", progress=False)
    # d: the 30x30 target found at a 2 px offset (28x28 overlap) beside 225 + 144 + 25 px off it; e: exact
    iou_d = 28 * 28 / (30 * 30 + 30 * 30 - 28 * 28 + 225 + 144 + 25)
    assert ev.model["changed_pairs"]["miou"] == pytest.approx(100 * (iou_d + 1.0) / 2, abs=1e-3)
    assert ev.model["miou"] == pytest.approx(100 * (iou_d + 1.0) / 5, abs=1e-3)   # the paper's rule: 0 for a, b, c
    assert "pairs where something moved alone" in markdown(ev, "stub")
