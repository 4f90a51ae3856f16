"""``rtd-edge eval``: the paper's metrics, the pixel-difference baseline, the error analysis, the report."""

import json
import subprocess
import sys

import cv2

import rtd_edge.cli
from rtd_edge.data import load_sample, sample_names
from rtd_edge.evaluation.report import DEFAULT_PIXEL_THRESHOLD, PIXEL_THRESHOLDS, pixel_difference
from rtd_edge.evaluation.metrics import Metrics
from rtd_edge.runtime import open_detector


def direct_metrics(model, split_dir):
    """What eval must report, computed here sample by sample."""
    detector, metrics = open_detector(model, backend="onnxruntime"), Metrics()
    for name in sample_names(split_dir):
        goal, current, mask = load_sample(split_dir, name)
        metrics.update(detector.detect(goal, current).mask[None], mask[None])
    return metrics.result()


def test_eval_reports_the_paper_metrics(toy_dataset, tiny_model, tmp_path, capsys):
    out = tmp_path / "r.json"
    code = rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), "--json", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    expected = direct_metrics(tiny_model, toy_dataset / "test")
    assert report["samples"] == 3
    for key in ("miou", "f1", "precision", "recall", "change_f1"):
        assert abs(report["model"][key] - expected[key]) < 1e-2
    assert report["pixel_difference"]["threshold_from"] == "valid split"
    assert report["pixel_difference"]["threshold"] in PIXEL_THRESHOLDS
    assert set(report["errors"]) >= {"failed_samples", "too_small", "out_of_view", "below_threshold",
                                     "door_drawer", "moved_object"}
    assert "pixel difference" in capsys.readouterr().out


def test_pixel_difference_threshold_is_the_best_on_valid(toy_dataset, tiny_model, tmp_path):
    out = tmp_path / "r.json"
    rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), "--json", str(out)])
    chosen = json.loads(out.read_text())["pixel_difference"]["threshold"]

    def valid_miou(t):
        m = Metrics()
        for name in sample_names(toy_dataset / "valid"):
            goal, current, mask = load_sample(toy_dataset / "valid", name)
            m.update((pixel_difference(goal, current) > t)[None], mask[None])
        return m.result()["miou"]

    assert valid_miou(chosen) == max(valid_miou(t) for t in PIXEL_THRESHOLDS)


def test_without_valid_split_the_default_threshold_is_used(toy_dataset, tiny_model, tmp_path):
    data = tmp_path / "only_test"
    data.mkdir()
    (data / "test").symlink_to(toy_dataset / "test")
    out = tmp_path / "r.json"
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(data), "--json", str(out)]) == 0
    diff = json.loads(out.read_text())["pixel_difference"]
    assert diff["threshold"] == DEFAULT_PIXEL_THRESHOLD and diff["threshold_from"] == "default"


def test_report_has_table_grid_and_per_sample_rows(toy_dataset, tiny_model, tmp_path):
    report = tmp_path / "report"
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset),
                              "--out", str(report)]) == 0
    assert "| method | mIoU |" in (report / "report.md").read_text()
    grid = cv2.imread(str(report / "samples.png"))
    assert grid.shape == (3 * 256, 4 * 256, 3)                 # 3 samples, goal | current | truth | prediction
    rows = (report / "per_sample.csv").read_text().splitlines()
    assert rows[0] == "name,iou,errors" and len(rows) == 4


def test_failed_samples_are_analysed(tmp_path, toy_dataset, tiny_model):
    out = tmp_path / "r.json"
    # A threshold no probability exceeds: nothing is predicted, every sample fails.
    rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(toy_dataset), "--json", str(out),
                       "--threshold", "1.0"])
    report = json.loads(out.read_text())
    assert report["model"]["miou"] == 0
    errors = report["errors"]
    assert errors["failed_samples"] == 3 and errors["moved_object"] == 3 and errors["door_drawer"] == 0
    small = sum(max(t["area_goal_px"], t["area_current_px"]) < 0.01 * 256 * 256
                for name in sample_names(toy_dataset / "test")
                for t in json.loads((toy_dataset / "test" / "meta" / f"{name}.json").read_text())["targets"])
    assert errors["too_small"] == small


def test_eval_runs_without_torch(toy_dataset, tiny_model, tmp_path, torch_blocked_env):
    out = tmp_path / "r.json"
    done = subprocess.run([sys.executable, "-m", "rtd_edge", "eval", "--model", str(tiny_model),
                           "--data", str(toy_dataset), "--json", str(out)],
                          env=torch_blocked_env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(out.read_text())["samples"] == 3


def test_missing_dataset_is_one_line(tmp_path, tiny_model, capsys):
    assert rtd_edge.cli.main(["eval", "--model", str(tiny_model), "--data", str(tmp_path / "nope")]) == 2
    assert "no such dataset folder" in capsys.readouterr().err
