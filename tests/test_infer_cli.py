"""``rtd-edge infer``: outputs, messages and exit codes, folder mode, the checkpoint backend."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import cv2
import numpy as np
import onnxruntime
import pytest

import rtd_edge.cli
from rtd_edge import detectors, model_files


@pytest.fixture
def cli(capsys):
    """cli(*args) -> (exit code, stdout, stderr) of ``rtd-edge infer ARGS`` in this process."""

    def run(*args):
        code = rtd_edge.cli.main(["infer", *map(str, args)])
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture
def pair(tmp_path, scene):
    """goal.png (256 x 256) and current.png (512 x 512, so the mask must be resized back to it).

    Each current pixel is doubled, so shrinking it to the model's 256 x 256 gives the scene back exactly.
    """
    goal, current, _ = scene
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(tmp_path / "current.png"), cv2.resize(current, (512, 512), interpolation=cv2.INTER_NEAREST))
    return tmp_path / "goal.png", tmp_path / "current.png"


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("rtd-edge infer: error: "), err
    for fragment in fragments:
        assert fragment in lines[-1], err


def test_without_outputs_prints_a_summary(cli, pair, tiny_model):
    code, out, err = cli(*pair, "--model", tiny_model, "--threads", 1)
    assert code == 0, err
    assert re.fullmatch(r"2 regions, \d+\.\d% changed, \d+ ms \(preprocess \d+, inference \d+, postprocess \d+\)\n", out)


def test_every_output_is_written(cli, pair, tiny_model, tmp_path, scene):
    out = {name: tmp_path / name for name in ("mask.png", "p.npy", "overlay.png", "r.json")}
    code, stdout, err = cli(*pair, "--model", tiny_model, "-o", out["mask.png"], "--probs", out["p.npy"],
                            "--overlay", out["overlay.png"], "--json", out["r.json"])
    assert code == 0, err
    assert stdout.endswith(f"; saved to {out['mask.png']}, {out['p.npy']}, {out['overlay.png']}, {out['r.json']}\n")
    mask = cv2.imread(str(out["mask.png"]), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and mask.shape == (512, 512)
    expected = np.zeros((512, 512), bool)
    for x, y, w, h in scene[2]:
        expected[2 * y:2 * (y + h), 2 * x:2 * (x + w)] = True
    assert set(np.unique(mask)) == {0, 255} and np.array_equal(mask == 255, expected)
    probs = np.load(out["p.npy"])
    assert probs.dtype == np.float32 and probs.shape == (256, 256)
    assert cv2.imread(str(out["overlay.png"]), cv2.IMREAD_UNCHANGED).shape == (512, 512, 3)
    report = json.loads(out["r.json"].read_text())
    assert len(report["regions"]) == 2 and report["current"] == str(pair[1])
    assert report["model"] == str(tiny_model)
    assert set(report["timings_ms"]) == {"preprocess", "inference", "postprocess"}


def test_threshold_changes_the_mask(cli, pair, tiny_model, tmp_path):
    code, _, err = cli(*pair, "--model", tiny_model, "--threshold", 0.4, "-o", tmp_path / "all.png")
    assert code == 0, err
    assert (cv2.imread(str(tmp_path / "all.png"), cv2.IMREAD_UNCHANGED) == 255).all()


@pytest.mark.parametrize("which", ["goal", "current"])
def test_refuses_to_overwrite_an_input(cli, pair, tiny_model, which):
    target = pair[0] if which == "goal" else pair[1]
    before = target.read_bytes()
    code, _, err = cli(*pair, "--model", tiny_model, "--overlay", target)
    assert code == 2
    assert_one_line_error(err, f"{target}: is an input")
    assert target.read_bytes() == before


def test_a_bad_output_path_fails_before_touching_the_others(cli, pair, tiny_model, tmp_path):
    existing = tmp_path / "mask.png"
    existing.write_bytes(b"the previous mask")
    code, _, err = cli(*pair, "--model", tiny_model, "-o", existing, "--json", tmp_path / "absent" / "r.json")
    assert code == 2
    assert_one_line_error(err, "output folder", "does not exist")
    assert existing.read_bytes() == b"the previous mask"


@pytest.mark.parametrize("args, fragments", [
    (["--threshold", "1.5"], ["threshold must be between 0 and 1"]),
    (["--threads", "0"], ["threads must be a positive integer"]),
    (["-o", "mask.jpg"], ["give it a .png name"]),
])
def test_bad_options_exit_2(cli, pair, tiny_model, args, fragments):
    code, _, err = cli(*pair, "--model", tiny_model, *args)
    assert code == 2
    assert_one_line_error(err, *fragments)


def test_unreadable_image_exits_2(cli, pair, tiny_model, tmp_path):
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    code, _, err = cli(pair[0], broken, "--model", tiny_model)
    assert code == 2
    assert_one_line_error(err, f"{broken}: cannot read image (not an image, or corrupt)")
    code, _, err = cli(pair[0], tmp_path / "absent.png", "--model", tiny_model)
    assert code == 2
    assert_one_line_error(err, "absent.png: cannot read image (no such file)")


def test_a_file_that_is_not_onnx_exits_2(cli, pair, tmp_path):
    model = tmp_path / "model.onnx"
    model.write_text("not a model")
    code, _, err = cli(*pair, "--model", model)
    assert code == 2
    assert_one_line_error(err, f"{model}: is neither an ONNX model nor a PyTorch checkpoint")


def test_a_failing_network_exits_1(cli, pair, make_model):
    code, _, err = cli(*pair, "--model", make_model(graph="nan"))
    assert code == 1
    assert_one_line_error(err, "non-finite logits")


def test_without_a_bundled_model_asks_for_one(cli, pair, monkeypatch):
    monkeypatch.setattr(model_files, "DEFAULT_MODEL", "models/not-shipped.onnx")
    code, _, err = cli(*pair)
    assert code == 2
    assert_one_line_error(err, "no default model is bundled yet", "--model")


def test_the_bundled_model_is_used_without_model(cli, pair, tiny_model, tmp_path, monkeypatch):
    package = tmp_path / "package"
    (package / "models").mkdir(parents=True)
    (package / "models" / "default.onnx").write_bytes(tiny_model.read_bytes())
    monkeypatch.setattr(model_files.resources, "files", lambda name: package if name == "rtd_edge" else None)
    code, out, err = cli(*pair)
    assert code == 0, err
    assert out.startswith("2 regions")


# --- folder mode -----------------------------------------------------------------------------------

@pytest.fixture
def folders(tmp_path, scene):
    """goals/ and currents/ with pairs a and b, one unpaired file on each side and a non-image."""
    goal, current, _ = scene
    goals, currents = tmp_path / "goals", tmp_path / "currents"
    goals.mkdir()
    currents.mkdir()
    for name in ("a.png", "b.png", "only_goal.png"):
        cv2.imwrite(str(goals / name), goal)
    for name in ("a.png", "b.png", "only_current.png"):
        cv2.imwrite(str(currents / name), current)
    (goals / "notes.txt").write_text("not an image")
    return goals, currents


def test_folders_pair_files_by_name_with_one_session(cli, folders, tiny_model, tmp_path, monkeypatch):
    sessions = []
    real_session = onnxruntime.InferenceSession

    def counting_session(*args, **kwargs):
        sessions.append(args)
        return real_session(*args, **kwargs)

    monkeypatch.setattr(onnxruntime, "InferenceSession", counting_session)
    out, reports = tmp_path / "masks", tmp_path / "reports"
    code, _, err = cli(*folders, "--model", tiny_model, "-o", out, "--json", reports)
    assert code == 0, err
    assert len(sessions) == 1
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png"]
    assert sorted(p.name for p in reports.iterdir()) == ["a.json", "b.json"]
    assert cv2.imread(str(out / "a.png"), cv2.IMREAD_UNCHANGED).max() == 255
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 2, err
    assert any("only_goal.png has no file of the same name" in w for w in warnings)
    assert any("only_current.png has no file of the same name" in w for w in warnings)


def test_folders_without_outputs_print_one_summary_per_pair(cli, folders, tiny_model):
    code, out, _ = cli(*folders, "--model", tiny_model)
    assert code == 0
    assert [line.split(":")[0] for line in out.splitlines()] == ["a.png", "b.png"]


def test_folders_without_any_pair_exit_2(cli, folders, tiny_model, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli(folders[0], empty, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2
    assert_one_line_error(err, "no file name is in both")
    assert not (tmp_path / "out").exists()


def test_a_broken_pair_is_skipped_and_reported(cli, folders, tiny_model, tmp_path):
    (folders[1] / "b.png").write_bytes(b"corrupt")
    code, _, err = cli(*folders, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2
    assert "skipped b.png" in err
    assert_one_line_error(err, "1 of 2 pairs failed")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.png"]


def test_folder_outputs_must_not_be_an_input_folder(cli, folders, tiny_model):
    code, _, err = cli(*folders, "--model", tiny_model, "-o", folders[1])
    assert code == 2
    assert_one_line_error(err, "is an input")
    assert sorted(p.name for p in folders[1].iterdir()) == ["a.png", "b.png", "only_current.png"]


def test_a_folder_and_a_file_do_not_mix(cli, folders, tiny_model):
    code, _, err = cli(folders[0], folders[1] / "a.png", "--model", tiny_model)
    assert code == 2
    assert_one_line_error(err, "must both be images or both be folders")


# --- checkpoints and the base install ------------------------------------------------------------

def test_checkpoint_runs_through_the_shared_pipeline(cli, tmp_path):
    from reference_fixture import CURRENT, EXPECTED_LOGITS, GOAL, build_authors_state_dict

    import torch

    checkpoint = tmp_path / "authors.pth"
    torch.save(build_authors_state_dict(), checkpoint)
    code, _, err = cli(GOAL, CURRENT, "--model", checkpoint, "--threads", 2,
                       "--probs", tmp_path / "p.npy", "-o", tmp_path / "m.png")
    assert code == 0, err
    logits = np.load(EXPECTED_LOGITS)[0].astype(np.float64)
    expected = np.exp(logits[1]) / np.exp(logits).sum(axis=0)
    np.testing.assert_allclose(np.load(tmp_path / "p.npy"), expected, atol=1e-4)
    mask = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED) == 255
    decided = np.abs(logits[1] - logits[0]) > 1e-3  # away from ties float32 may flip
    assert np.array_equal(mask[decided], (logits[1] > logits[0])[decided])


def test_base_install_runs_onnx_and_explains_checkpoints(tmp_path, pair, tiny_model, torch_blocked_env):
    env = torch_blocked_env
    checkpoint = tmp_path / "model.pth"
    checkpoint.write_bytes(b"\x80\x02stand-in pickle: never read without torch")
    onnx_run = subprocess.run([sys.executable, "-m", "rtd_edge", "infer", *map(str, pair), "--model", str(tiny_model),
                               "-o", str(tmp_path / "m.png")], env=env, capture_output=True, text=True, timeout=120)
    assert onnx_run.returncode == 0, onnx_run.stderr
    assert (tmp_path / "m.png").is_file()
    torch_run = subprocess.run([sys.executable, "-m", "rtd_edge", "infer", *map(str, pair), "--model", str(checkpoint)],
                               env=env, capture_output=True, text=True, timeout=120)
    assert torch_run.returncode == 2
    assert "Traceback" not in torch_run.stderr
    assert_one_line_error(torch_run.stderr, f"{checkpoint}: a PyTorch checkpoint needs the [train] extra", "ONNX")
