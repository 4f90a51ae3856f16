"""``rtd-edge infer``: outputs, messages and exit codes, folder mode, one goal against a folder, the checkpoint
backend."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import onnxruntime
import pytest

from rtd_edge.model import files as model_files
from rtd_edge.runtime.detector import Detector, GoalFeatures

from helpers import build_goal_cache


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("rtd-edge infer: error: "), err
    for fragment in fragments:
        assert fragment in lines[-1], err


def test_without_outputs_prints_a_summary(cli, pair, tiny_model):
    code, out, err = cli(*pair, "--model", tiny_model, "--threads", 1)
    assert code == 0, err
    assert re.fullmatch(r"2 regions, \d+\.\d% changed, \d+ ms \(preprocess \d+, inference \d+, postprocess \d+\) "
                        r"by tiny\.onnx on (onnxruntime|openvino) (float32|bfloat16)\n", out)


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
    assert report["model"] == str(tiny_model) and report["model_name"] == tiny_model.name
    assert report["decision"] == "argmax" and report["threshold"] is None
    assert set(report["timings_ms"]) == {"preprocess", "inference", "postprocess"}


def test_threshold_changes_the_mask(cli, pair, tiny_model, tmp_path):
    # every pixel over 0.4, kept where the images look alike as well
    code, _, err = cli(*pair, "--model", tiny_model, "--threshold", 0.4, "--min-difference", 0,
                       "-o", tmp_path / "all.png")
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
    (["--threshold", "1.5"], ["threshold must be a number between 0 and 1"]),
    (["--threads", "0"], ["threads must be a positive integer"]),
    (["--min-difference", "-1"], ["min_difference must be a number of grey levels from 0 to 255"]),
    (["-o", "mask.jpg"], ["give it a .png name"]),
    (["--probs", "p.png"], ["p.png: the probabilities are written as a numpy array (.npy); give it a .npy name"]),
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


COMPUTED_SHAPE = "the ConstantOfShape node that outputs 'zeros': its shape input 'big_shape' is computed when the graph"


@pytest.mark.parametrize("graph, backend, line", [
    # every backend reads each tensor's shape from the graph before it opens it (rtd_edge/model/shapes.py), so each
    # is refused before anything is allocated: the zeros' size computed from the goal's shape, or from its values
    ("outsized", "onnxruntime", COMPUTED_SHAPE),
    ("outsized", "openvino", COMPUTED_SHAPE),
    ("outsized_by_value", "onnxruntime", COMPUTED_SHAPE),
    ("outsized_by_value", "openvino", COMPUTED_SHAPE),
    # inputs of symbolic size: no tensor's shape is known before the graph runs
    ("outsized_late", "onnxruntime", "input 'goal' has shape [1, 3, ?, ?]: a model's inputs must have fixed shapes"),
    ("outsized_late", "openvino", "input 'goal' has shape [1, 3, ?, ?]: a model's inputs must have fixed shapes"),
])
def test_logits_larger_than_the_contract_are_refused_and_nothing_is_written(cli, pair, make_model, tmp_path,
                                                                           graph, backend, line):
    model = make_model(graph=graph)
    outputs = [tmp_path / "mask.png", tmp_path / "p.npy", tmp_path / "r.json", tmp_path / "overlay.png"]
    got, _, err = cli(*pair, "--model", model, "--backend", backend, "-o", outputs[0], "--probs", outputs[1],
                      "--json", outputs[2], "--overlay", outputs[3])
    assert got == 2
    assert_one_line_error(err, line)
    assert not any(p.exists() for p in outputs)


def test_without_a_bundled_model_asks_for_one(cli, pair, monkeypatch):
    monkeypatch.setitem(model_files.BUNDLED_MODELS, model_files.DEFAULT_MODEL_NAME, "bundled/not-shipped")
    code, _, err = cli(*pair)
    assert code == 2
    assert_one_line_error(err, "bundled/not-shipped.onnx) is not in this install", "--model")


def test_the_bundled_model_is_used_without_model(cli, pair, tiny_model, tmp_path, monkeypatch):
    package = tmp_path / "package"
    (package / "bundled").mkdir(parents=True)
    (package / "bundled" / "small.onnx").write_bytes(tiny_model.read_bytes())   # the default
    monkeypatch.setattr(model_files.resources, "files", lambda name: package if name == "rtd_edge" else None)
    code, out, err = cli(*pair)
    assert code == 0, err
    assert out.startswith("2 regions")


# --- folder mode -----------------------------------------------------------------------------------

def test_folders_pair_files_by_name_with_one_session(cli, folders, tiny_model, tmp_path, monkeypatch):
    sessions = []
    real_session = onnxruntime.InferenceSession

    def counting_session(*args, **kwargs):
        sessions.append(args)
        return real_session(*args, **kwargs)

    monkeypatch.setattr(onnxruntime, "InferenceSession", counting_session)
    out, reports = tmp_path / "masks", tmp_path / "reports"
    code, _, err = cli(*folders, "--model", tiny_model, "-o", out, "--json", reports, "--backend", "onnxruntime")
    assert code == 0, err
    assert len(sessions) == 1
    assert sorted(p.name for p in out.iterdir()) == ["a.png", "b.png"]
    assert sorted(p.name for p in reports.iterdir()) == ["a.json", "b.json"]
    assert cv2.imread(str(out / "a.png"), cv2.IMREAD_UNCHANGED).max() == 255
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 2, err
    assert any("only_goal.png has no file of the same name" in w for w in warnings)
    assert any("only_current.png has no file of the same name" in w for w in warnings)


def test_folders_without_outputs_print_one_summary_per_pair_then_the_totals(cli, folders, tiny_model, tmp_path):
    code, out, _ = cli(*folders, "--model", tiny_model)
    assert code == 0
    lines = out.splitlines()
    assert [line.split(":")[0] for line in lines[:2]] == ["a.png", "b.png"]
    assert re.fullmatch(r"2 pairs, \d+ ms per pair \(median\), 2 without a partner of the same name", lines[2]), out
    code, out, _ = cli(*folders, "--model", tiny_model, "-o", tmp_path / "m")
    assert out.splitlines()[-1].endswith(f"; saved to {tmp_path / 'm'}") and len(out.splitlines()) == 3


def test_folders_without_any_pair_exit_2(cli, folders, tiny_model, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli(folders[0], empty, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2
    assert_one_line_error(err, "no file name is in both")
    assert not (tmp_path / "out").exists()


def test_a_broken_pair_is_skipped_and_reported(cli, folders, tiny_model, tmp_path):
    (folders[1] / "b.png").write_bytes(b"corrupt")
    code, out, err = cli(*folders, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2
    assert "skipped b.png" in err
    assert_one_line_error(err, "1 of 2 pairs failed")
    assert re.fullmatch(r"1 pair, \d+ ms per pair \(median\), 1 failed, 2 without a partner of the same name; "
                        r"saved to .*out", out.splitlines()[-1]), out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.png"]


@pytest.mark.parametrize("mode", ["two folders", "one goal"])
def test_links_to_nothing_and_special_files_named_like_images_are_reported(cli, folders, tiny_model, tmp_path, mode):
    goals, currents = folders
    (currents / "broken.png").symlink_to(tmp_path / "nowhere.png")
    (currents / "loop.png").symlink_to(currents / "loop.png")
    os.mkfifo(currents / "fifo.png")
    first = [goals] if mode == "two folders" else [goals / "a.png"]
    code, _, err = cli(*first, currents, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 0, err
    skipped = sorted(line for line in err.splitlines() if "skipped" in line)
    assert skipped == [f"rtd-edge infer: warning: skipped {currents / 'broken.png'}: a link that leads nowhere "
                       "(broken or looping)",
                       f"rtd-edge infer: warning: skipped {currents / 'fifo.png'}: not a regular file",
                       f"rtd-edge infer: warning: skipped {currents / 'loop.png'}: a link that leads nowhere "
                       "(broken or looping)"]


def test_folder_outputs_must_not_be_an_input_folder(cli, folders, tiny_model):
    code, _, err = cli(*folders, "--model", tiny_model, "-o", folders[1])
    assert code == 2
    assert_one_line_error(err, "is an input")
    assert sorted(p.name for p in folders[1].iterdir()) == ["a.png", "b.png", "only_current.png"]


def test_a_goal_folder_and_a_current_file_do_not_mix(cli, folders, tiny_model, tmp_path):
    code, out, err = cli(folders[0], folders[1] / "a.png", "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2 and out == ""
    assert_one_line_error(err, f"{folders[1] / 'a.png'}: is not a folder, but GOAL {folders[0]} is")
    assert not (tmp_path / "out").exists()


# --- one goal against a folder (the patrol) --------------------------------------------------------

PATROL_SUMMARY = r"3 pairs, \d+ ms per pair \(median\), the goal "


@pytest.fixture
def patrol(tmp_path, scene):
    """goal.png and nows/ with a.png (two boxes moved), b.png (the same at 512 x 512), c.png (nothing moved)."""
    goal, current, _ = scene
    nows = tmp_path / "nows"
    nows.mkdir()
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(nows / "a.png"), current)
    cv2.imwrite(str(nows / "b.png"), cv2.resize(current, (512, 512), interpolation=cv2.INTER_NEAREST))
    cv2.imwrite(str(nows / "c.png"), goal)
    (nows / "notes.txt").write_text("not an image")
    return tmp_path / "goal.png", nows


@pytest.fixture
def cached_tiny_model(tmp_path, tiny_model):
    """The tiny "diff" model with its goal-caching graphs beside it."""
    model = tmp_path / "cached" / "tiny.onnx"
    model.parent.mkdir()
    shutil.copy(tiny_model, model)
    build_goal_cache(model)
    return model


def count_calls(monkeypatch, owner, name):
    """Wrap ``owner.name`` so that each call's arguments are recorded; returns the list of them."""
    calls, real = [], getattr(owner, name)

    def recording(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, recording)
    return calls


def test_one_goal_is_encoded_once_for_a_folder(cli, patrol, cached_tiny_model, tmp_path, monkeypatch):
    goal, nows = patrol
    encodes = count_calls(monkeypatch, Detector, "encode_goal")
    detects = count_calls(monkeypatch, Detector, "detect")
    masks, reports = tmp_path / "masks", tmp_path / "reports"
    code, out, err = cli(goal, nows, "--model", cached_tiny_model, "-o", masks, "--json", reports)
    assert code == 0, err
    assert len(encodes) == 1
    assert len(detects) == 3 and all(isinstance(args[1], GoalFeatures) for args in detects)
    assert sorted(p.name for p in masks.iterdir()) == ["a.png", "b.png", "c.png"]
    assert json.loads((reports / "b.json").read_text())["goal"] == str(goal)
    for name in ("a.png", "b.png", "c.png"):   # the same masks as each pair run on its own
        single = tmp_path / f"single_{name}"
        assert cli(goal, nows / name, "--model", cached_tiny_model, "-o", single)[0] == 0
        assert np.array_equal(cv2.imread(str(masks / name), cv2.IMREAD_UNCHANGED),
                              cv2.imread(str(single), cv2.IMREAD_UNCHANGED)), name
    assert cv2.imread(str(masks / "a.png"), cv2.IMREAD_UNCHANGED).max() == 255
    assert cv2.imread(str(masks / "c.png"), cv2.IMREAD_UNCHANGED).max() == 0


def test_one_goal_prints_a_line_per_image_then_the_totals(cli, patrol, cached_tiny_model, tmp_path):
    code, out, err = cli(*patrol, "--model", cached_tiny_model, "-o", tmp_path / "masks")
    assert code == 0, err
    lines = out.splitlines()
    assert [line.split(":")[0] for line in lines[:3]] == ["a.png", "b.png", "c.png"]
    assert lines[0].endswith(f"; saved to {tmp_path / 'masks' / 'a.png'}")
    assert re.fullmatch(PATROL_SUMMARY + r"encoded once in \d+ ms; saved to " + re.escape(str(tmp_path / "masks")),
                        lines[3]), out
    assert len(lines) == 4
    code, out, _ = cli(*patrol, "--model", cached_tiny_model, "-o", tmp_path / "masks", "--quiet")
    assert code == 0 and out == ""


def test_one_goal_without_a_goal_cache_is_read_once(cli, patrol, tiny_model, monkeypatch):
    from rtd_edge.runtime import images

    goal, nows = patrol
    encodes = count_calls(monkeypatch, Detector, "encode_goal")
    reads = count_calls(monkeypatch, images, "read_image")
    code, out, err = cli(goal, nows, "--model", tiny_model)
    assert code == 0, err
    assert encodes == []
    assert [args[0] for args in reads].count(goal) == 1
    assert re.fullmatch(PATROL_SUMMARY + r"read once in \d+ ms \(this model does not cache goals\)",
                        out.splitlines()[-1]), out


def test_one_goal_skips_a_broken_image_and_fails_at_the_end(cli, patrol, tiny_model, tmp_path):
    goal, nows = patrol
    (nows / "b.png").write_bytes(b"corrupt")
    code, out, err = cli(goal, nows, "--model", tiny_model, "-o", tmp_path / "masks")
    assert code == 2
    assert "skipped b.png" in err
    assert_one_line_error(err, "1 of 3 pairs failed")
    assert re.fullmatch(r"2 pairs, \d+ ms per pair \(median\), the goal read once .*", out.splitlines()[-1])
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == ["a.png", "c.png"]


@pytest.mark.parametrize("target, fragment", [("nows", "is an input"), ("goal", "exists and is not a folder")])
def test_one_goal_outputs_must_not_be_the_inputs(cli, patrol, tiny_model, target, fragment):
    goal, nows = patrol
    before = {p: p.read_bytes() for p in [goal, *nows.iterdir()]}
    code, out, err = cli(goal, nows, "--model", tiny_model, "--overlay", {"nows": nows, "goal": goal}[target])
    assert code == 2 and out == ""
    assert_one_line_error(err, fragment)
    assert {p: p.read_bytes() for p in [goal, *nows.iterdir()]} == before


def test_one_goal_output_file_may_not_overwrite_the_goal(cli, patrol, tiny_model, tmp_path):
    goal, nows = patrol
    masks = tmp_path / "masks"
    masks.mkdir()
    inside = masks / "a.png"    # the goal where the mask of nows/a.png would go
    inside.write_bytes(goal.read_bytes())
    code, _, err = cli(inside, nows, "--model", tiny_model, "-o", masks)
    assert code == 2
    assert_one_line_error(err, f"{inside}: is an input")
    assert inside.read_bytes() == goal.read_bytes()


def test_one_goal_refuses_stdin_and_an_empty_folder(cli, patrol, tiny_model, tmp_path):
    goal, nows = patrol
    code, _, err = cli("-", nows, "--model", tiny_model)
    assert code == 2
    assert_one_line_error(err, "- (stdin) is one image")
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = cli(goal, empty, "--model", tiny_model, "-o", tmp_path / "out")
    assert code == 2
    assert_one_line_error(err, f"{empty}: holds no image")
    assert not (tmp_path / "out").exists()


# --- checkpoints and the base install ------------------------------------------------------------

def test_checkpoint_runs_through_the_shared_pipeline(cli, tmp_path):
    from reference_fixture import CURRENT, EXPECTED_LOGITS, GOAL, build_authors_state_dict

    import torch

    checkpoint = tmp_path / "authors.pth"
    torch.save(build_authors_state_dict(), checkpoint)
    code, _, err = cli(GOAL, CURRENT, "--model", checkpoint, "--threads", 2, "--min-area", 0, "--min-difference", 0,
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


def test_odd_file_names_cannot_split_or_abort_the_output(tiny_model, tmp_path, scene):
    goal, current, _ = scene
    goals, nows = tmp_path / "goals", tmp_path / "nows"
    for folder in (goals, nows):
        folder.mkdir()
        for name in ("a\nforged: 0 regions.png", "Ä.png"):
            cv2.imwrite(str(folder / name), goal if folder == goals else current)
    env = {**__import__("os").environ, "PYTHONIOENCODING": "ascii"}
    done = subprocess.run([sys.executable, "-m", "rtd_edge", "infer", str(goals), str(nows), "--model",
                           str(tiny_model), "-o", str(tmp_path / "masks")], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 3 and lines[0].startswith("a\\nforged: 0 regions.png: ") and lines[1].startswith("\\xc4.png: ")
    assert sorted(p.name for p in (tmp_path / "masks").iterdir()) == sorted(["a\nforged: 0 regions.png", "Ä.png"])
