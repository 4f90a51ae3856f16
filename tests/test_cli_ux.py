"""What a new user meets: printed confirmations, help texts, --version, file kinds, specks, labels."""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import zipfile
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import rtd_edge.cli
from helpers import build_goal_cache
from rtd_edge.model import files as model_files
from rtd_edge.runtime import backends
from rtd_edge.errors import InputError
from rtd_edge.model.files import CHECKPOINT, ONNX, default_model_path, model_kind
from rtd_edge.model.protobuf import read_onnx
from rtd_edge.runtime import open_detector, render_overlay
from rtd_edge.runtime.outputs import MIN_FONT_SCALE, LabelStyle, region_label

SUMMARY = (r"\d+ regions?, \d+\.\d% changed, \d+ ms \(preprocess \d+, inference \d+, postprocess \d+\) "
           r"by \S+ on (onnxruntime|openvino|torch) (int8|float32|bfloat16)")


def run_cli(capsys, *args):
    code = rtd_edge.cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


# --- 1: the Python API ---------------------------------------------------------------------------

def test_detector_without_a_path_opens_the_bundled_model():
    detector = open_detector(threads=1, backend="onnxruntime")
    assert detector.name == str(default_model_path())


def test_load_model_without_torch_gives_the_install_hint(torch_blocked_env):
    run = subprocess.run([sys.executable, "-c", "import rtd_edge; rtd_edge.load_model('ckpt.pth')"],
                         env=torch_blocked_env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert run.stderr.strip().splitlines()[-1] == (
        "ModuleNotFoundError: rtd_edge.load_model needs PyTorch: install the [train] or [export] extra "
        "(pip install 'rtd-edge[train]')")


# --- 2: confirmation of what was written ---------------------------------------------------------

def test_a_pair_with_outputs_prints_its_summary_and_where_it_went(cli, pair, tiny_model, tmp_path):
    mask, report, overlay = tmp_path / "m.png", tmp_path / "r.json", tmp_path / "o.png"
    code, out, err = cli(*pair, "--model", tiny_model, "-o", mask, "--json", report, "--overlay", overlay)
    assert code == 0, err
    assert re.fullmatch(SUMMARY + re.escape(f"; saved to {mask}, {overlay}, {report}") + "\n", out)


def test_quiet_prints_nothing(cli, pair, tiny_model, tmp_path):
    code, out, err = cli(*pair, "--model", tiny_model, "-o", tmp_path / "m.png", "--quiet")
    assert code == 0, err
    assert out == "" and (tmp_path / "m.png").is_file()


def test_folder_mode_prints_one_line_per_pair_with_its_files(cli, folders, tiny_model, tmp_path):
    masks = tmp_path / "masks"
    code, out, err = cli(*folders, "--model", tiny_model, "-o", masks)
    assert code == 0, err
    lines = out.splitlines()
    assert len(lines) == 3 and lines[2].startswith("2 pairs, ")     # then the totals
    for line, name in zip(lines, ("a", "b")):
        assert re.fullmatch(f"{name}.png: " + SUMMARY + re.escape(f"; saved to {masks / (name + '.png')}"), line)
    code, out, _ = cli(*folders, "--model", tiny_model, "-o", masks, "-q")
    assert code == 0 and out == ""


def test_make_dataset_prints_the_preview_path(capsys, tmp_path, monkeypatch):
    import rtd_edge.sim

    def fake_make_dataset(out, counts, seed, workers, preview, profile, no_change_share):
        (out / "preview.png").parent.mkdir(parents=True, exist_ok=True)
        (out / "preview.png").write_bytes(b"png")
        return {"statistics": {"all": {"targets_per_kind": {}, "mask_cover": {"mean": 0.0}}}}

    monkeypatch.setattr(rtd_edge.sim, "make_dataset", fake_make_dataset)
    code, out, err = run_cli(capsys, "make-dataset", "-o", tmp_path / "d", "--train", 1, "--valid", 0, "--test", 0,
                             "--preview")
    assert code == 0, err
    assert out.splitlines()[-1] == f"preview in {tmp_path / 'd' / 'preview.png'}"


def test_make_dataset_draws_no_bar_into_a_redirected_stderr(tmp_path):
    run = subprocess.run([sys.executable, "-m", "rtd_edge", "make-dataset", "-o", str(tmp_path / "d"), "--train", "1",
                          "--valid", "0", "--test", "0", "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "%|" not in run.stderr and "sample/s" not in run.stderr, run.stderr


# --- 4: file kinds -------------------------------------------------------------------------------

@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(2)}, path)
    return path


def test_kinds_are_told_by_bytes_not_names(tmp_path, tiny_model, checkpoint):
    onnx_named_pt = shutil.copy(tiny_model, tmp_path / "model.pt")
    checkpoint_named_onnx = shutil.copy(checkpoint, tmp_path / "weights.onnx")
    legacy = tmp_path / "legacy.pth"
    torch.save({"w": torch.zeros(2)}, legacy, _use_new_zipfile_serialization=False)
    other_zip = tmp_path / "other.pt"
    with zipfile.ZipFile(other_zip, "w") as archive:
        archive.writestr("readme.txt", "not a checkpoint")
    text = tmp_path / "notes.onnx"
    text.write_text("hello\n")
    assert model_kind(onnx_named_pt) == ONNX
    assert model_kind(checkpoint_named_onnx) == CHECKPOINT
    assert model_kind(legacy) == CHECKPOINT
    assert model_kind(other_zip) is None
    assert model_kind(text) is None


def test_an_onnx_model_given_as_a_checkpoint_is_called_one(capsys, tmp_path, tiny_model):
    code, _, err = run_cli(capsys, "export", tiny_model, "-o", tmp_path / "out.onnx")
    assert code == 2
    assert err.strip() == f"rtd-edge export: error: {tiny_model}: is an ONNX model, not a PyTorch checkpoint"


def test_a_checkpoint_given_as_an_onnx_model_is_called_one(checkpoint):
    with pytest.raises(InputError) as err:
        open_detector(checkpoint, backend="onnxruntime")
    assert str(err.value).startswith(f"{checkpoint}: --backend onnxruntime cannot run a PyTorch checkpoint")
    with pytest.raises(InputError) as err:
        backends.BACKENDS["onnxruntime"].open(checkpoint, None, "float32")   # the backend alone says so too
    assert str(err.value).startswith(f"{checkpoint}: is a PyTorch checkpoint, not an ONNX model")


def test_a_file_of_neither_kind_is_called_neither(capsys, pair, tmp_path):
    junk = tmp_path / "model.pt"
    junk.write_bytes(b"\x00\x01 not a model")
    code, _, err = run_cli(capsys, "infer", *pair, "--model", junk)
    assert code == 2
    assert err.strip() == f"rtd-edge infer: error: {junk}: is neither an ONNX model nor a PyTorch checkpoint"


def test_info_describes_an_onnx_model(capsys, tmp_path, tiny_model):
    model = shutil.copy(tiny_model, tmp_path / "model.onnx")
    code, out, err = run_cli(capsys, "info", model)
    assert code == 0, err
    lines = out.splitlines()
    size_mb = model.stat().st_size / 1e6
    assert lines[0] == f"ONNX model      {model} ({size_mb:.1f} MB, float32, opset ai.onnx 17)"
    assert lines[1] == "inputs          goal [1, 3, 256, 256], current [1, 3, 256, 256]"
    assert lines[2] == "outputs         logits [1, 2, 256, 256]"
    assert lines[3] == "contract        256x256 BGR, x * 0.0078125 - 1, class 1 = changed"
    assert lines[4] == "source          sha256 " + "0" * 64
    assert lines[5].startswith("goal cache      none")
    assert "pickled" not in out


def test_info_lists_the_goal_cache_graphs_as_json(capsys, tmp_path, tiny_model):
    model = shutil.copy(tiny_model, tmp_path / "model.onnx")
    goal_lane, detect = build_goal_cache(model)
    code, out, err = run_cli(capsys, "info", model, "--json", "-")
    assert code == 0, err
    report = json.loads(out)
    assert report["goal_cache"] == [str(goal_lane), str(detect)]
    assert report["opsets"] == read_onnx(model).opsets == {"": 17}
    assert report["precision"] == "float32" and report["size_bytes"] == model.stat().st_size


# --- 5, 6: --version and help texts --------------------------------------------------------------

def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        rtd_edge.cli.main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"rtd-edge {version('rtd-edge')}\n"


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = rtd_edge.cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("name", sorted(subcommands()))
def test_every_command_and_option_is_described_with_its_default(name):
    parser = subcommands()[name]
    assert parser.description, f"{name} has no description"
    text = parser.format_help()
    assert "(default: None)" not in text
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{name} {action.option_strings or action.dest} has no help"
        shown = parser._get_formatter()._get_help_string(action) % {"default": action.default}
        flag = action.nargs == 0 and not isinstance(action, argparse.BooleanOptionalAction)
        if action.option_strings and action.default is not None and not flag:
            assert shown.count("default") == 1, f"{name} {action.option_strings}: {shown!r}"


def test_train_help_shows_each_default_once(capsys):
    with pytest.raises(SystemExit):
        rtd_edge.cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--epochs EPOCHS epochs in all (the cosine schedule spans them) (default: 100)" in text
    assert "--warmup-steps WARMUP_STEPS linear warm-up steps (default: the recipe's) --patience" in text


def test_threads_means_the_same_in_every_command():
    threads = {name: next(a for a in parser._actions if "--threads" in a.option_strings)
               for name, parser in subcommands().items()
               if any("--threads" in a.option_strings for a in parser._actions)}
    assert set(threads) == {"bench", "eval", "infer", "ros"}
    assert len({(a.help, a.default, a.type) for a in threads.values()}) == 1


# --- 8: a file name as a folder --------------------------------------------------------------------

def test_folder_mode_refuses_an_output_folder_named_like_a_file(cli, folders, tiny_model, tmp_path):
    code, _, err = cli(*folders, "--model", tiny_model, "-o", tmp_path / "single.png")
    assert code == 2
    assert err.strip().splitlines()[-1] == (
        f"rtd-edge infer: error: {tmp_path / 'single.png'}: looks like a file name, but in folder mode "
        "--mask names a folder that gets one file per pair")
    assert not (tmp_path / "single.png").exists()


# --- 9: specks and labels --------------------------------------------------------------------------

def test_min_area_drops_smaller_regions_from_mask_and_regions(tiny_model, scene):
    goal, current, boxes = scene
    detector = open_detector(tiny_model, threads=1, backend="onnxruntime")
    areas = [w * h for _, _, w, h in boxes]
    everything = detector.detect(goal, current)
    assert sorted(r.area for r in everything.regions) == sorted(areas)
    kept = detector.detect(goal, current, min_area=min(areas) + 1)
    assert [r.area for r in kept.regions] == [max(areas)]
    assert kept.mask.sum() == max(areas)
    at_the_limit = detector.detect(goal, current, min_area=min(areas))
    assert np.array_equal(at_the_limit.mask, everything.mask)


def test_infer_min_area_reaches_the_report(cli, pair, tiny_model, tmp_path, scene):
    smallest = min(w * h for _, _, w, h in scene[2]) * 4      # the current image is twice the size
    code, out, err = cli(*pair, "--model", tiny_model, "--json", tmp_path / "r.json", "--min-area", smallest + 1)
    assert code == 0, err
    assert out.startswith("1 region, ")
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["min_area"] == smallest + 1 and len(report["regions"]) == 1
    code, _, err = cli(*pair, "--model", tiny_model, "--min-area", -1)
    assert code == 2 and "min_area" in err


def test_the_overlay_labels_each_box_with_its_number_and_probability(tiny_model, scene):
    goal, current, boxes = scene
    result = open_detector(tiny_model, threads=1, backend="onnxruntime").detect(goal, current)
    assert region_label(1, result.regions[0]) == f"1 {result.regions[0].mean_probability:.2f}"
    overlay = render_overlay(current, result)
    x, y, _, _ = result.regions[0].bbox
    label = overlay[:y, x:x + 40]
    rows_drawn = np.flatnonzero((label != current[:y, x:x + 40]).any(axis=(1, 2)))
    assert len(rows_drawn) >= 14      # a legible label above the box (1/18 of 256 px tall), not a stray pixel
    legend = overlay[-16:, :200]
    assert (legend == 0).mean() > 0.5 and (legend == 255).any()   # the legend line: white on black


def test_infer_drops_specks_under_the_smallest_simulated_target_by_default(cli, pair, tiny_model, tmp_path, capsys):
    from rtd_edge.runtime.regions import SMALLEST_TARGET_PX

    code, _, err = cli(*pair, "--model", tiny_model, "--json", tmp_path / "r.json")
    assert code == 0, err
    assert json.loads((tmp_path / "r.json").read_text())["min_area"] == SMALLEST_TARGET_PX == 20
    with pytest.raises(SystemExit):
        rtd_edge.cli.main(["infer", "--help"])
    assert "the smallest target in view in the simulator's test split" in " ".join(capsys.readouterr().out.split())


def test_labels_grow_with_the_image_and_stay_legible_when_small():
    small, large = LabelStyle.for_image((64, 96)), LabelStyle.for_image((2048, 4096))
    assert small.font_scale == MIN_FONT_SCALE and small.thickness == 1
    assert large.font_scale > small.font_scale and large.thickness > small.thickness
    (_, digit_height), _ = cv2.getTextSize("1 0.99", cv2.FONT_HERSHEY_SIMPLEX, small.font_scale, small.thickness)
    assert digit_height >= 8


def test_model_kind_of_an_unreadable_path_is_none(tmp_path):
    assert model_files.model_kind(tmp_path / "absent.onnx") is None


# --- 3: long steps say what they do; bars only on a terminal --------------------------------------

def test_bench_says_what_it_times_and_draws_its_bar_on_a_terminal_only(capsys, monkeypatch, tiny_model):
    code, out, err = run_cli(capsys, "bench", "--model", tiny_model, "--runs", 1, "--warmup", 0)
    assert code == 0 and tiny_model.name in out and "bench: 100%" not in err   # a pipe: lines, no bar
    assert "rtd-edge bench: round 1 of 1 timed" in err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    code, _, err = run_cli(capsys, "bench", "--model", tiny_model, "--runs", 1, "--warmup", 0)
    assert code == 0
    timing = [line for line in err.splitlines() if line.startswith("rtd-edge bench: timing ")]
    # the model on ONNX Runtime, then on each OpenVINO precision this CPU runs natively
    names = [f"{tiny_model.name} onnxruntime float32"]
    if backends.installed("openvino"):
        native = backends.BACKENDS["openvino"].native_precisions()
        names += [f"{tiny_model.name} openvino {p}" for p in ("float32", "bfloat16") if p in native]
    plural = "s" if len(names) > 1 else ""
    assert timing == [f"rtd-edge bench: timing {len(names)} configuration{plural}, 0 + 1 runs each, in turns: "
                      + ", ".join(names)]
    assert "bench: 100%" in err and " timed" not in err             # the bar, on a terminal


def test_eval_draws_no_bar_into_a_pipe(capsys, tiny_model, toy_dataset):
    code, out, err = run_cli(capsys, "eval", "--model", tiny_model, "--data", toy_dataset)
    assert code == 0, err
    assert "evaluating test" not in err and "pixel-difference threshold" not in err


# --- stdin and stdout ----------------------------------------------------------------------------

def _run_cli(*args, stdin: bytes = b""):
    """rtd-edge in a subprocess, for real stdin/stdout pipes."""
    done = subprocess.run([sys.executable, "-m", "rtd_edge", *map(str, args)], input=stdin,
                          capture_output=True, timeout=120)
    return done.returncode, done.stdout, done.stderr.decode()


def test_current_from_stdin_and_mask_to_stdout_match_the_file_paths(pair, tiny_model, tmp_path):
    goal, current = pair
    mask = tmp_path / "m.png"
    code, out, err = _run_cli("infer", goal, current, "--model", tiny_model, "-o", mask)
    assert code == 0, err
    code, out, err = _run_cli("infer", goal, "-", "--model", tiny_model, "-o", "-",
                              stdin=Path(current).read_bytes())
    assert code == 0, err
    assert out == mask.read_bytes()                       # the PNG, and nothing else, on stdout
    assert "saved to stdout" in err and len(err.splitlines()) == 1


def test_goal_from_stdin(pair, tiny_model):
    goal, current = pair
    code, out, err = _run_cli("infer", "-", current, "--model", tiny_model, stdin=Path(goal).read_bytes())
    assert code == 0, err
    assert out.decode().startswith(tuple(f"{n} region" for n in range(100)))


@pytest.mark.parametrize("args, stdin, problem", [
    (("-", "-"), b"", "cannot both be -"),
    (("GOAL", "-"), b"", "empty input"),
    (("GOAL", "-"), b"not an image at all", "not an image, or corrupt"),
    (("GOAL", "CUR", "--json", "-"), b"", "only the mask (-o -) can go to stdout"),
])
def test_stdin_and_stdout_misuse_is_one_line(pair, tiny_model, args, stdin, problem):
    goal, current = pair
    args = [{"GOAL": goal, "CUR": current}.get(a, a) for a in args]
    code, out, err = _run_cli("infer", *args, "--model", tiny_model, stdin=stdin)
    assert code == 2 and out == b""
    assert len(err.splitlines()) == 1 and problem in err, err


def test_stdin_from_a_terminal_is_refused_not_waited_on(pair, tiny_model):
    import os
    import pty

    goal, _ = pair
    controller, terminal = pty.openpty()
    try:
        done = subprocess.run([sys.executable, "-m", "rtd_edge", "infer", str(goal), "-", "--model", str(tiny_model)],
                              stdin=terminal, capture_output=True, timeout=60)
    finally:
        os.close(controller)
        os.close(terminal)
    assert done.returncode == 2 and b"stdin is a terminal" in done.stderr


def test_folder_mode_refuses_stdout(tmp_path, tiny_model):
    for side in ("g", "c"):
        (tmp_path / side).mkdir()
    code, out, err = _run_cli("infer", tmp_path / "g", tmp_path / "c", "--model", tiny_model, "-o", "-")
    assert code == 2 and "in folder mode" in err
    assert not (Path.cwd() / "-").exists()


# --- one convention for outputs: -o names where results go; --json FILE writes JSON ---------------

@pytest.mark.parametrize("argv, dest, value", [
    (["train", "--data", "d", "-o", "r"], "out", "r"),
    (["train", "--data", "d", "--out", "r"], "out", "r"),
    (["eval", "--data", "d", "-o", "rep"], "report", Path("rep")),
    (["eval", "--data", "d", "--out", "rep"], "report", Path("rep")),
    (["make-dataset", "-o", "ds"], "out", Path("ds")),
    (["make-dataset", "--out", "ds"], "out", Path("ds")),
    (["bench", "g.png", "c.png"], "images", [Path("g.png"), Path("c.png")]),
    (["info", "m.onnx", "--json", "-"], "json", "-"),
    (["info", "m.onnx", "--json", "r.json"], "json", "r.json"),
])
def test_each_option_parses_as_its_help_says(argv, dest, value):
    assert getattr(rtd_edge.cli.build_parser().parse_args(argv), dest) == value


@pytest.mark.parametrize("argv, problem", [
    (["make-dataset"], "the following arguments are required: -o/--out"),
    (["make-dataset", "-o", "ds", "more"], "unrecognized arguments: more"),
    (["bench", "g.png"], "give the pair as GOAL CUR (two images), got 1"),
    (["bench", "g.png", "c.png", "--pair", "g.png", "c.png"], "unrecognized arguments: --pair"),
    (["info", "--json", "m.onnx"], "--json m.onnx: names a model file as the JSON to write"),
    (["info", "m.onnx", "--json"], "argument --json: expected one argument"),
])
def test_an_output_or_pair_given_wrongly_is_one_error_line(argv, problem, capsys):
    try:
        code = rtd_edge.cli.main(argv)
    except SystemExit as stop:   # argparse's own refusals: its usage line, then the one error line
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert problem in err[-1] and [line for line in err if "error:" in line] == err[-1:]


def test_info_json_prints_or_writes_a_file(tiny_model, tmp_path, capsys):
    assert rtd_edge.cli.main(["info", str(tiny_model), "--json", "-"]) == 0
    printed = json.loads(capsys.readouterr().out)
    report = tmp_path / "info.json"
    assert rtd_edge.cli.main(["info", str(tiny_model), "--json", str(report)]) == 0
    assert f"described in {report}" in capsys.readouterr().out
    assert json.loads(report.read_text()) == printed
    before = tiny_model.read_bytes()
    assert rtd_edge.cli.main(["info", "--json", str(tiny_model)]) == 2           # a FILE before any MODEL: refused,
    assert "give the MODEL first" in capsys.readouterr().err                       # and the file left as it was
    assert tiny_model.read_bytes() == before
    assert rtd_edge.cli.main(["info", str(tiny_model), "--json", str(tiny_model)]) == 2   # never over its input
    assert "is an input" in capsys.readouterr().err


def test_labels_of_close_regions_do_not_cover_each_other_or_their_own_box():
    from rtd_edge.runtime.outputs import place_labels

    style = LabelStyle.for_image((300, 451))
    # five boxes side by side and stacked, 6 pixels apart (the newcomer's 451x300 photo had such a cluster)
    boxes = [(100 + 40 * i, 120, 30, 20) for i in range(3)] + [(100, 146, 30, 20), (140, 146, 30, 20)]
    sizes = [style.label_size(f"{i + 1} 0.87") for i in range(len(boxes))]
    corners = place_labels(boxes, sizes, (300, 451))
    rects = [(*c, w, h) for c, (w, h) in zip(corners, sizes)]
    for i, a in enumerate(rects):
        assert 0 <= a[0] and a[0] + a[2] <= 451 and 0 <= a[1] and a[1] + a[3] <= 300
        assert not any(overlapping(a, b) for b in rects[i + 1:]), (i, rects)
        assert not overlapping(a, boxes[i])


def test_a_label_at_the_images_edge_stays_inside_it():
    from rtd_edge.runtime.outputs import place_labels

    style = LabelStyle.for_image((64, 96))
    size = style.label_size("1 0.99")
    (x, y), = place_labels([(90, 0, 6, 10)], [size], (64, 96))
    assert x + size[0] <= 96 and y >= 10        # right-aligned into the image, below the box at the top edge


def overlapping(a, b) -> bool:
    return a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]


@pytest.mark.parametrize("command", ["infer", "eval", "ros"])
def test_min_difference_help_says_the_defaults_the_code_uses(command, capsys):
    from rtd_edge.runtime.regions import MIN_DIFFERENCE, SMALLEST_TARGET_PX

    with pytest.raises(SystemExit):
        rtd_edge.cli.main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"fewer than {SMALLEST_TARGET_PX} pixels" in text and f"(default: {MIN_DIFFERENCE:g};" in text
