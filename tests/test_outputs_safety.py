"""Outputs never replace special files or inputs, a failing command changes no output, and killed
writes leave no temporary files behind (rtd_edge/files/outputs.py and every command's output checks)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge.errors import InputError, RuntimeFailure
from rtd_edge.files.outputs import OutputSet, write_bytes_atomic, write_text_atomic


def run(capsys, *args):
    """(exit code, last stderr line) of ``rtd-edge ARGS`` in this process."""
    code = rtd_edge.cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    assert not any("Traceback" in line for line in err)
    return code, err[-1] if err else ""


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("goal.png", "current.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    return tmp_path / "goal.png", tmp_path / "current.png"


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "fifo.png"   # a name every output option takes
    os.mkfifo(path)
    return path


@pytest.fixture
def char_device(tmp_path):
    """A character device to write to: a fresh copy of /dev/null as root, else /dev/null itself
    (which a user other than root cannot replace, whatever the code does)."""
    if os.geteuid() == 0:
        path = tmp_path / "null"
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    else:
        path = Path("/dev/null")
    assert stat.S_ISCHR(os.stat(path).st_mode)
    return path


def hidden_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --- item 1: special files are refused, never replaced ------------------------------------------

@pytest.mark.parametrize("option", ["-o", "--json", "--probs", "--overlay"])
def test_infer_refuses_a_fifo_as_any_output(capsys, pair, tiny_model, fifo, option):
    code, err = run(capsys, "infer", *pair, "--model", tiny_model, option, fifo)
    assert code == 2
    assert f"{fifo}: is a FIFO" in err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_infer_refuses_a_character_device(capsys, pair, tiny_model, char_device):
    code, err = run(capsys, "infer", *pair, "--model", tiny_model, "--json", char_device)
    assert code == 2
    assert "is a character device" in err
    assert stat.S_ISCHR(os.lstat(char_device).st_mode)


def test_a_link_to_a_fifo_is_refused_too(capsys, pair, tiny_model, fifo, tmp_path):
    link = tmp_path / "link.png"
    link.symlink_to(fifo)
    code, err = run(capsys, "infer", *pair, "--model", tiny_model, "--json", link)
    assert code == 2 and "is a FIFO" in err
    assert link.is_symlink() and stat.S_ISFIFO(os.lstat(fifo).st_mode)


@pytest.mark.parametrize("command", ["bench", "eval", "export"])
def test_every_command_refuses_a_fifo_output(capsys, tiny_model, fifo, tmp_path, command):
    argv = {"bench": ["bench", "--model", tiny_model, "--runs", "1", "--json", fifo],
            "eval": ["eval", "--model", tiny_model, "--data", tmp_path / "data", "--json", fifo],
            "export": ["export", tmp_path / "ckpt.pt", "-o", fifo]}[command]
    (tmp_path / "data").mkdir()
    (tmp_path / "ckpt.pt").write_bytes(b"not read: the output is refused first")
    code, err = run(capsys, *argv)
    assert code == 2 and "is a FIFO" in err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_writers_refuse_special_files_whatever_calls_them(fifo, char_device):
    # train, make-dataset and eval -o write through these, after their own checks.
    for path in (fifo, char_device):
        with pytest.raises(InputError, match="outputs are written only to regular files"):
            write_text_atomic(path, "x")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and stat.S_ISCHR(os.lstat(char_device).st_mode)


# --- item 2: every file and folder a command reads is protected from its outputs ----------------

@pytest.fixture
def model(tmp_path, tiny_model):
    path = tmp_path / "m.onnx"
    shutil.copy(tiny_model, path)
    return path


@pytest.mark.parametrize("target", ["m.onnx", "m.goal.onnx", "m.detect.onnx", "hard_link", "via_dots"])
def test_infer_never_writes_over_the_model_or_its_siblings(capsys, pair, model, tmp_path, target):
    path = tmp_path / target
    if target == "hard_link":
        os.link(model, path)
    elif target == "via_dots":
        (tmp_path / "sub").mkdir()
        path = tmp_path / "sub" / ".." / "m.onnx"
    elif target != "m.onnx":   # one goal-caching graph alone: the runtime reads it once the other is there
        path.write_bytes(b"a goal-caching graph")
    before = {p.name: p.read_bytes() for p in tmp_path.glob("m.*")}
    code, err = run(capsys, "infer", *pair, "--model", model, "--json", path)
    assert code == 2 and "is an input" in err
    assert {p.name: p.read_bytes() for p in tmp_path.glob("m.*")} == before


def test_infer_never_writes_over_a_checkpoint(capsys, pair, tmp_path):
    checkpoint = tmp_path / "ckpt.pth"
    checkpoint.write_bytes(b"weights")
    code, err = run(capsys, "infer", *pair, "--model", checkpoint, "--probs", checkpoint)
    assert code == 2 and f"{checkpoint}: is an input" in err
    assert checkpoint.read_bytes() == b"weights"


@pytest.fixture
def dataset(tmp_path):
    mask = tmp_path / "ds" / "test" / "mask"
    mask.mkdir(parents=True)
    (mask / "000000.png").write_bytes(b"the ground truth")
    return tmp_path / "ds"


@pytest.mark.parametrize("option, target, fragment", [
    ("--json", "test/mask/000000.png", "is inside an input folder"),
    ("--json", "test/../test/mask/000000.png", "is inside an input folder"),
    ("--out", "test/mask", "is inside an input folder"),
    ("--out", ".", "is an input folder"),
])
def test_eval_never_writes_into_its_dataset(capsys, tiny_model, dataset, option, target, fragment):
    code, err = run(capsys, "eval", "--model", tiny_model, "--data", dataset, option, dataset / target)
    assert code == 2 and fragment in err
    assert (dataset / "test" / "mask" / "000000.png").read_bytes() == b"the ground truth"
    assert sorted(p.name for p in (dataset / "test" / "mask").iterdir()) == ["000000.png"]


def test_a_link_cannot_lead_an_output_into_the_dataset(capsys, tiny_model, dataset, tmp_path):
    (tmp_path / "elsewhere").symlink_to(dataset / "test" / "mask")
    code, err = run(capsys, "eval", "--model", tiny_model, "--data", dataset,
                    "--json", tmp_path / "elsewhere" / "000000.png")
    assert code == 2 and "is inside an input folder" in err
    assert (dataset / "test" / "mask" / "000000.png").read_bytes() == b"the ground truth"


def test_export_never_writes_over_its_checkpoint_through_the_goal_cache(capsys, tmp_path):
    checkpoint = tmp_path / "m.goal.onnx"   # named like the goal graph of -o m.onnx
    checkpoint.write_bytes(b"weights")
    code, err = run(capsys, "export", checkpoint, "-o", tmp_path / "m.onnx", "--goal-cache")
    assert code == 2 and "is an input" in err
    assert checkpoint.read_bytes() == b"weights"


@pytest.fixture
def weight_map(tmp_path):
    """A copy of the bundled small model: NAME.onnx, its goal-caching graphs and NAME.weights.json, the map that
    rebuilds its checkpoint from their weights (no .pt ships, so those graphs are the only copy of them)."""
    from rtd_edge.model import contract
    from rtd_edge.model.files import bundled_model_path, weight_map_path

    bundled = bundled_model_path("small")
    for source in (bundled, *contract.goal_cache_paths(bundled), weight_map_path(bundled)):
        shutil.copy(source, tmp_path / source.name)
    return tmp_path / "small.weights.json"


@pytest.mark.parametrize("command", [
    ["export", "{map}", "-o", "small.goal.onnx"],
    ["export", "{map}", "-o", "small.onnx", "--goal-cache"],
    ["export", "{map}", "-o", "small.onnx", "--bundle", "--calib", "{data}"],
    ["info", "{map}", "--json", "small.detect.onnx"],
    ["eval", "--model", "{map}", "--data", "{data}", "--json", "small.goal.onnx"],
    ["infer", "{goal}", "{current}", "--model", "small.onnx", "--backend", "torch", "--json", "small.weights.json"],
    ["infer", "{goal}", "{current}", "--model", "{map}", "--backend", "torch", "--json", "small.onnx"],
    ["bench", "--model", "small.onnx", "--checkpoint", "{map}", "--json", "small.detect.onnx"],
])
def test_no_output_replaces_a_file_a_weight_map_is_rebuilt_from(capsys, pair, weight_map, toy_dataset, tmp_path,
                                                                 monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.glob("small.*")}
    fields = {"map": weight_map, "data": toy_dataset, "goal": pair[0], "current": pair[1]}
    code, err = run(capsys, *(arg.format(**fields) for arg in command))
    assert code == 2 and "is an input" in err, err
    assert {p.name: p.read_bytes() for p in tmp_path.glob("small.*")} == before


def test_make_dataset_refuses_an_unrelated_folder(capsys, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "dataset.json").write_text('{"mine": true}')
    code, err = run(capsys, "make-dataset", "-o", folder, "--train", "0", "--valid", "0", "--test", "0")
    assert code == 2 and "other than an rtd-edge dataset" in err
    assert sorted(p.name for p in folder.iterdir()) == ["dataset.json"]
    assert (folder / "dataset.json").read_text() == '{"mine": true}'


def test_make_dataset_continues_its_own_folders(tmp_path):
    from rtd_edge.files.outputs import temp_file_pattern
    from rtd_edge.sim import make_dataset

    interrupted = tmp_path / "interrupted"   # killed before its first dataset.json
    (interrupted / "train" / "goal").mkdir(parents=True)
    leftover = interrupted / f".dataset.json.{2**22 + 1}.abcdefgh.tmp.json"
    leftover.write_text("half")
    assert temp_file_pattern(interrupted / "dataset.json").fullmatch(leftover.name)
    make_dataset(interrupted, {}, workers=1)
    assert "generator_version" in json.loads((interrupted / "dataset.json").read_text())
    assert not leftover.exists()   # its writer is gone: removed when dataset.json was written
    make_dataset(interrupted, {}, workers=1)   # and again, now that it has a dataset.json


def test_train_refuses_a_folder_with_run_files_but_no_state(capsys, tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "best.pt").write_bytes(b"the best weights")
    code, err = run(capsys, "train", "--data", tmp_path / "data", "--out", tmp_path / "run")
    assert code == 2 and "best.pt: is there without a state.pt" in err
    assert (tmp_path / "run" / "best.pt").read_bytes() == b"the best weights"


@pytest.mark.parametrize("case", ["out in data", "init in out"])
def test_train_keeps_its_inputs(capsys, tmp_path, case):
    data, out = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    out.mkdir()
    init = out / "best.pt"
    init.write_bytes(b"weights to start from")
    argv = ["train", "--data", data, "--out", data / "run"] if case == "out in data" else \
        ["train", "--data", data, "--out", out, "--init", init]
    code, err = run(capsys, *argv)
    assert code == 2 and ("is inside an input folder" in err if case == "out in data" else "is an input" in err)
    assert sorted(p.name for p in data.iterdir()) == []
    assert init.read_bytes() == b"weights to start from"


# --- item 8: a failing command changes no output -------------------------------------------------

def test_an_unwritable_output_is_found_before_the_others_are_replaced(capsys, pair, tiny_model, tmp_path):
    mask = tmp_path / "m.png"
    mask.write_bytes(b"the previous mask")
    # As root, os.access calls /proc writable; only creating a file there fails.
    code, err = run(capsys, "infer", *pair, "--model", tiny_model, "-o", mask, "--json", "/proc/r.json")
    assert code == 2 and "not writable" in err
    assert mask.read_bytes() == b"the previous mask"


def test_a_pair_whose_last_output_fails_writes_none(capsys, pair, tiny_model, tmp_path, monkeypatch):
    from rtd_edge.runtime import outputs

    def failing_report(path, result, **extra):
        raise RuntimeFailure(f"{path}: cannot write (disk full)")

    monkeypatch.setattr(outputs, "save_report", failing_report)
    mask = tmp_path / "m.png"
    mask.write_bytes(b"the previous mask")
    code, err = run(capsys, "infer", *pair, "--model", tiny_model, "-o", mask, "--json", tmp_path / "r.json")
    assert code == 1 and "disk full" in err
    assert mask.read_bytes() == b"the previous mask" and not (tmp_path / "r.json").exists()
    assert hidden_files(tmp_path) == []


def test_an_output_set_commits_all_or_nothing(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    with pytest.raises(RuntimeFailure):
        with OutputSet():
            write_text_atomic(a, "new a")
            with OutputSet():   # joins the outer set: nothing is committed here
                write_text_atomic(b, "new b")
            assert a.read_text() == "old a" and not b.exists()
            raise RuntimeFailure("a later step failed")
    assert a.read_text() == "old a" and not b.exists() and hidden_files(tmp_path) == []
    with OutputSet() as outputs:
        write_text_atomic(b, "new b")
        assert outputs.staged(b).read_text() == "new b" and not b.exists()
    assert b.read_text() == "new b" and hidden_files(tmp_path) == []


def test_export_checks_the_calibration_data_before_writing(capsys, tmp_path):
    import torch

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network import RTDNet
    from helpers import tiny

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "tiny.pt", RTDNet(tiny("paper")))
    (tmp_path / "empty").mkdir()
    code, err = run(capsys, "export", tmp_path / "tiny.pt", "-o", tmp_path / "m.onnx", "--int8",
                    "--calib", tmp_path / "empty")
    assert code == 2 and "empty" in err and "calibration" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "tiny.pt"]


# --- item 10: no temporary files left behind -------------------------------------------------------

def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_stale_temporary_files_of_a_target_are_removed_at_its_next_write(tmp_path):
    target = tmp_path / "m.onnx"
    stale = tmp_path / f".m.onnx.{dead_pid()}.abcdefgh.tmp.onnx"
    live = tmp_path / f".m.onnx.{os.getpid()}.abcdefgh.tmp.onnx"     # a write of a running process
    others = [tmp_path / f".other.onnx.{dead_pid()}.abcdefgh.tmp.onnx", tmp_path / ".m.onnx.notes"]
    for path in (stale, live, *others):
        path.write_bytes(b"x")
    write_bytes_atomic(target, b"model")
    assert target.read_bytes() == b"model"
    assert not stale.exists() and live.exists() and all(p.exists() for p in others)


def test_sigterm_during_a_write_removes_its_temporary_file_and_exits_143(tmp_path):
    script = textwrap.dedent("""
        import os, signal, sys, time
        import rtd_edge.cli
        import rtd_edge.cli.infer as infer
        from rtd_edge.files.outputs import atomic_path

        def slow_write(args):
            with atomic_path(args.json) as tmp:
                tmp.write_bytes(b"half a model")
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(20)

        infer.run = slow_write
        sys.exit(rtd_edge.cli.main(["infer", "g.png", "c.png", "--json", sys.argv[1]]))
    """)
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path / "r.json")], capture_output=True,
                            text=True, timeout=20)
    assert result.returncode == 143, result.stderr
    assert result.stderr.strip() == "rtd-edge infer: terminated"
    assert list(tmp_path.iterdir()) == []


def catches_sigterm(pid: int) -> bool:
    """Whether process ``pid`` has a handler for SIGTERM (the CLI's, installed before the command runs)."""
    status = Path(f"/proc/{pid}/status").read_text()
    caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def test_sigterm_ends_infer_and_info_while_the_backend_never_returns(pair, tmp_path):
    """A model whose Loop runs 2^62 trips keeps the main thread in ONNX Runtime for good: the stop
    must still end each command within seconds, with its one line and 143 (info measures auto's choice)."""
    import time

    from helpers import build_model

    model = build_model(tmp_path / "endless.onnx", graph="endless")
    env = {**os.environ, "RTD_EDGE_AUTO": "measure"}
    commands = [["infer", *map(str, pair), "--model", str(model), "--backend", "onnxruntime", "--threads", "1"],
                ["info", str(model)]]
    processes = [subprocess.Popen([sys.executable, "-m", "rtd_edge", *command], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=env) for command in commands]
    try:
        deadline = time.monotonic() + 60
        while not all(p.poll() is None and catches_sigterm(p.pid) for p in processes):
            assert time.monotonic() < deadline and all(p.poll() is None for p in processes), "did not start"
            time.sleep(0.1)
        time.sleep(3)                                   # into the Loop by now
        assert all(p.poll() is None for p in processes)
        for p in processes:
            p.send_signal(signal.SIGTERM)
        stopped = time.monotonic()
        for command, p in zip(commands, processes):
            _, err = p.communicate(timeout=20)
            assert time.monotonic() - stopped < 15, command[0]
            assert p.returncode == 143 and err.strip().endswith(f"rtd-edge {command[0]}: terminated"), err
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
                p.wait()


def test_temporary_files_carry_the_pid_of_their_writer(tmp_path):
    from rtd_edge.files.outputs import atomic_path

    with atomic_path(tmp_path / "r.json") as tmp:
        assert tmp.name.startswith(f".r.json.{os.getpid()}.") and tmp.name.endswith(".tmp.json")


def test_an_output_name_too_long_for_its_temporary_file_is_refused_before_the_work(tmp_path, capsys):
    import rtd_edge.cli
    from rtd_edge.files.outputs import NAME_MAX, TEMP_NAME_OVERHEAD

    longest = NAME_MAX - TEMP_NAME_OVERHEAD - len(".png")
    goal = tmp_path / "g.png"
    cv2.imwrite(str(goal), np.zeros((32, 32, 3), np.uint8))
    for stem_length in (244, 304):   # legal but too long for the temporary name; past NAME_MAX itself
        target = tmp_path / ("m" * (stem_length - 4) + ".png")
        code = rtd_edge.cli.main(["infer", str(goal), str(goal), "-o", str(target)])
        err = capsys.readouterr().err
        assert code == 2 and "file name too long" in err and f"at most {longest}" in err, err
        assert "internal error" not in err and len(list(tmp_path.iterdir())) == 1


def test_a_kill_between_the_renames_of_one_infer_never_mixes_two_runs(pair, tiny_model, tmp_path):
    # A first run's outputs, then a second run (other images) killed -9 at its second rename.
    goal, current = pair
    outs = {"-o": tmp_path / "m.png", "--probs": tmp_path / "p.npy", "--overlay": tmp_path / "o.png",
            "--json": tmp_path / "r.json"}
    args = [str(a) for option, path in outs.items() for a in (option, path)]
    assert rtd_edge.cli.main(["infer", str(goal), str(current), "--model", str(tiny_model), *args]) == 0
    first = {path: path.read_bytes() for path in outs.values()}
    cv2.imwrite(str(tmp_path / "other.png"), np.full((64, 64, 3), 200, np.uint8))
    script = textwrap.dedent("""
        import os, signal, sys
        import rtd_edge.cli, rtd_edge.files.outputs as output_files
        renames, rename = [], output_files._rename_into_place

        def killed_at_the_second(tmp, path):
            renames.append(path)
            if len(renames) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
            rename(tmp, path)

        output_files._rename_into_place = killed_at_the_second
        sys.exit(rtd_edge.cli.main(sys.argv[1:]))
    """)
    result = subprocess.run([sys.executable, "-c", script, "infer", str(goal), str(tmp_path / "other.png"),
                             "--model", str(tiny_model), *args], capture_output=True, text=True, timeout=60)
    assert result.returncode == -signal.SIGKILL, result.stderr
    left = [path for path in outs.values() if path.exists()]
    assert len(left) == 1 and left[0].read_bytes() != first[left[0]]   # one new file, no old one beside it
