"""Silent wrong results and bad input taken for bugs: resumed datasets and runs, checkpoint
containers and dtypes, non-finite losses and weights, --debug, a closed stdout."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import rtd_edge.cli
from helpers import write_toy_split
from reference_fixture import build_authors_state_dict
from rtd_edge.network.checkpoint import load_model, save_checkpoint
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.network import RTDNet
from helpers import tiny


def run(capsys, *args):
    code = rtd_edge.cli.main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def one_line(err: list[str], *words: str) -> None:
    assert len(err) == 1, err
    for word in words:
        assert word in err[0], err[0]


# --- the one helper for "first line of an error" ---------------------------------------------

def test_first_line_skips_blank_and_prefixed_lines_and_never_fails():
    assert first_line(RuntimeError("\n  \nthe reason\nmore")) == "the reason"
    assert first_line(RuntimeError("Exception from a.cpp:1:\nthe reason"), skip=("Exception from ",)) == "the reason"
    assert first_line(RuntimeError()) == "RuntimeError"
    assert first_line(KeyError("")) == "''"
    assert first_line("") == ""


# --- the CLI's error handling ------------------------------------------------------------------

def test_debug_shows_the_traceback_and_keeps_the_exit_code(tmp_path, capsys):
    code = rtd_edge.cli.main(["--debug", "info", str(tmp_path / "missing.pt")])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" in err and err.strip().splitlines()[-1].endswith("no such model file")


PRINTS_THEN_EXITS = """
import sys
import rtd_edge.cli, rtd_edge.cli.info as info
info.run = lambda args: print({text})
sys.exit(rtd_edge.cli.main(["info", "x"]))
"""


@pytest.mark.parametrize("text", ["'one line'", "'many lines\\n' * 20000"], ids=["buffered", "beyond-the-pipe"])
def test_a_closed_stdout_ends_quietly(text):
    child = subprocess.Popen([sys.executable, "-c", PRINTS_THEN_EXITS.format(text=text)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    child.stdout.close()                     # the reader is gone before the command writes
    err = child.stderr.read()
    assert child.wait(timeout=60) == rtd_edge.cli.EXIT_STDOUT_CLOSED
    assert err == b""


# --- checkpoints: containers, key collisions, dtypes ----------------------------------------

def saved(tmp_path, payload, name="bad.pt") -> Path:
    path = tmp_path / name
    torch.save(payload, path)
    return path


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> dict:
    """The content of one of our checkpoints, of a tiny network."""
    path = tmp_path_factory.mktemp("ours") / "ours.pt"
    save_checkpoint(path, RTDNet(tiny("paper")))
    return torch.load(path, weights_only=True)


def edited(payload: dict, **changes) -> dict:
    return {**payload, **changes}


MALFORMED = [
    ("state_dict a list", lambda p: edited(p, state_dict=[1, 2]), "'state_dict' is not a mapping"),
    ("state_dict of strings", lambda p: edited(p, state_dict={"w": "x"}), "'state_dict' is not a mapping"),
    ("state_dict with int keys", lambda p: edited(p, state_dict={3: torch.zeros(1)}), "'state_dict' is not a mapping"),
    ("meta a list", lambda p: edited(p, meta=[1, 2]), "'meta' is a list"),
    ("config a list", lambda p: edited(p, config=[1]), "'config' is a list"),
    ("no state_dict", lambda p: {k: v for k, v in p.items() if k != "state_dict"}, "no 'state_dict'"),
    ("num_heads 0", lambda p: edited(p, config={**p["config"], "num_heads": 0}), "config"),
    ("string patch size", lambda p: edited(p, config={**p["config"], "patch_size": "4"}), "config"),
]


@pytest.mark.parametrize("change,problem", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_checkpoints_of_ours_are_input_errors(ours, tmp_path, capsys, change, problem):
    path = saved(tmp_path, change(ours))
    code, err = run(capsys, "info", path)
    assert code == 2
    one_line(err, str(path), problem)


@pytest.mark.parametrize("dtype", [torch.complex64, torch.int64, torch.bool])
def test_our_weights_must_be_floating_point(ours, tmp_path, dtype):
    state = dict(ours["state_dict"])
    state["head.classifier.weight"] = state["head.classifier.weight"].to(dtype)
    with pytest.raises(InputError, match=r"'head\.classifier\.weight' holds .*floating-point"):
        load_model(saved(tmp_path, edited(ours, state_dict=state)))


def test_half_and_double_weights_still_load(ours, tmp_path):
    state = {k: v.double() if v.is_floating_point() else v for k, v in ours["state_dict"].items()}
    state["head.classifier.weight"] = state["head.classifier.weight"].to(torch.bfloat16)
    model = load_model(saved(tmp_path, edited(ours, state_dict=state)))
    loaded = model.state_dict()
    assert all(v.dtype == torch.float32 for v in loaded.values() if v.is_floating_point())
    assert torch.equal(loaded["head.classifier.weight"], state["head.classifier.weight"].float())


@pytest.fixture(scope="module")
def authors() -> dict:
    return build_authors_state_dict()


def test_a_key_with_and_without_the_data_parallel_prefix_is_refused(authors, tmp_path):
    state = {**authors, "module.classifier.weight": torch.zeros_like(authors["classifier.weight"])}
    with pytest.raises(InputError, match=r"both 'classifier\.weight' and 'module\.classifier\.weight'"):
        load_model(saved(tmp_path, state))


@pytest.mark.parametrize("dtype", [torch.complex64, torch.int64, torch.bool])
def test_authors_weights_must_be_floating_point(authors, tmp_path, dtype):
    state = {**authors, "classifier.weight": authors["classifier.weight"].to(dtype)}
    with pytest.raises(InputError, match=r"'classifier\.weight' holds .*floating-point"):
        load_model(saved(tmp_path, state))


def test_authors_integer_buffers_must_stay_int64(authors, tmp_path):
    key = next(k for k in authors if k.endswith("num_batches_tracked"))
    state = {**authors, key: authors[key].float()}
    with pytest.raises(InputError, match=rf"'{key}' holds torch.float32, the authors' model needs torch.int64"):
        load_model(saved(tmp_path, state))


# --- export: non-finite weights ------------------------------------------------------------

def test_export_of_non_finite_weights_says_so(ours, tmp_path, capsys):
    state = dict(ours["state_dict"])
    state["head.classifier.bias"] = torch.full_like(state["head.classifier.bias"], float("nan"))
    path = saved(tmp_path, edited(ours, state_dict=state))
    code, err = run(capsys, "export", path, "-o", tmp_path / "m.onnx")
    assert code == 2
    one_line(err, str(path), "weights are not finite", "'head.classifier.bias'")
    assert not (tmp_path / "m.onnx").exists()


# --- train: arguments, run folder, state.pt, non-finite loss ---------------------------------

@pytest.fixture(scope="module", autouse=True)
def tiny_network():
    """Every run here trains test_model's tiny network, not the paper's: the same code, a fraction of the time."""
    import rtd_edge.training.loop

    class TinyConfigs:
        @staticmethod
        def for_variant(variant, **overrides):
            return dataclasses.replace(tiny(variant), **overrides)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(rtd_edge.training.loop, "RTDConfig", TinyConfigs)   # where build_model reads it
        yield


def train(capsys, data, out, *extra):
    return run(capsys, "train", "--data", data, "--out", out, "--recipe", "cpu", "--size", "64", "--epochs", "1",
               "--batch-size", "2", "--val-batch-size", "2", "--workers", "0", "--max-train-samples", "2",
               "--max-val-samples", "2", *extra)


def resume(capsys, data, out):
    """``train --resume`` leaving out what the run is (its variant, size, samples: the run's own)."""
    return run(capsys, "train", "--data", data, "--out", out, "--resume", "--epochs", "1", "--val-batch-size", "2",
               "--workers", "0", "--max-val-samples", "2")


@pytest.mark.parametrize("lr", ["nan", "inf", "-inf", "0"])
def test_lr_must_be_positive_and_finite(toy_dataset, tmp_path, capsys, lr):
    code, err = train(capsys, toy_dataset, tmp_path / "run", f"--lr={lr}")
    assert code == 2
    one_line(err, "--lr")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("option", ["--checkpoint-minutes", "--dropout"])
def test_nan_is_not_a_number_of_minutes_or_a_rate(toy_dataset, tmp_path, capsys, option):
    code, err = train(capsys, toy_dataset, tmp_path / "run", option, "nan")
    assert code == 2
    one_line(err, option)


def test_negative_workers_are_refused(toy_dataset, tmp_path, capsys):
    code, err = train(capsys, toy_dataset, tmp_path / "run", "--workers", "-1")
    assert code == 2
    one_line(err, "--workers")


def test_out_onto_a_file_is_refused(toy_dataset, tmp_path, capsys):
    out = tmp_path / "notes.txt"
    out.write_text("mine\n")
    code, err = train(capsys, toy_dataset, out)
    assert code == 2
    one_line(err, str(out), "not a folder")
    assert out.read_text() == "mine\n"


@pytest.fixture(scope="module")
def stopped_run(toy_dataset, tmp_path_factory) -> Path:
    """A run folder whose state.pt was written after one step of two (the first epoch's)."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    assert rtd_edge.cli.main(["train", "--data", str(toy_dataset), "--out", str(out), "--variant", "small",
                              "--recipe", "cpu", "--size", "64", "--batch-size", "2", "--workers", "0",
                              "--max-train-samples", "4", "--max-val-samples", "2", "--stop-after-steps", "1"]) == 0
    return out


def damaged_copy(stopped_run: Path, tmp_path: Path, damage) -> Path:
    out = tmp_path / "run"
    out.mkdir()
    state = torch.load(stopped_run / "state.pt", weights_only=True)
    damage(state)
    torch.save(state, out / "state.pt")
    return out


DAMAGES = [
    ("no optimizer", lambda s: s.pop("optimizer"), "no 'optimizer'"),
    ("no settings", lambda s: s.pop("settings"), "no 'settings'"),
    ("progress a list", lambda s: s.update(progress=[]), "'progress' is a list"),
    ("progress without history", lambda s: s["progress"].pop("history"), "no history"),
    ("foreign weights", lambda s: s.update(model={"x": torch.zeros(1)}), "damaged training state"),
    ("foreign optimizer", lambda s: s.update(optimizer={"state": {}}), "damaged training state"),
]


@pytest.mark.parametrize("damage,problem", [d[1:] for d in DAMAGES], ids=[d[0] for d in DAMAGES])
def test_a_damaged_state_is_refused_on_resume(toy_dataset, stopped_run, tmp_path, capsys, damage, problem):
    out = damaged_copy(stopped_run, tmp_path, damage)
    code, err = resume(capsys, toy_dataset, out)
    assert code == 2
    one_line(err, str(out / "state.pt"), problem)


@pytest.fixture
def nan_loss(monkeypatch):
    import rtd_edge.training.loop

    real = rtd_edge.training.loop.rtd_loss
    monkeypatch.setattr(rtd_edge.training.loop, "rtd_loss", lambda logits, y, dice: real(logits, y, dice) * float("nan"))


def test_a_non_finite_loss_stops_a_new_run(toy_dataset, tmp_path, capsys, nan_loss):
    out = tmp_path / "run"
    code, err = train(capsys, toy_dataset, out)
    assert code == RuntimeFailure.exit_code == 1
    one_line(err, "not finite at step 1 (epoch 1)", "no state.pt was written")
    assert not (out / "state.pt").exists() and not (out / "best.pt").exists()


def test_weights_blown_up_by_a_step_are_never_saved(toy_dataset, tmp_path, capsys):
    # A rate beyond float32 turns the weights infinite in the step whose loss was still finite;
    # one step an epoch, so best.pt and state.pt would be written right after it.
    out = tmp_path / "run"
    code, err = train(capsys, toy_dataset, out, "--lr", "1e300")
    assert code == 1
    one_line(err, "the weights are not finite at step 1 (epoch 1)", "no state.pt was written")
    assert not (out / "state.pt").exists() and not (out / "best.pt").exists()


def test_a_non_finite_loss_keeps_the_state_from_before(toy_dataset, stopped_run, tmp_path, capsys, nan_loss):
    out = tmp_path / "run"
    shutil.copytree(stopped_run, out)
    before = (out / "state.pt").read_bytes()
    code, err = resume(capsys, toy_dataset, out)
    assert code == 1
    one_line(err, "not finite at step 2 (epoch 1)", "state.pt from before is kept")
    assert (out / "state.pt").read_bytes() == before
    assert not (out / "best.pt").exists()


# --- eval: meta records, its report (-o) ------------------------------------------------------------

@pytest.fixture
def one_sample(tmp_path) -> Path:
    data = tmp_path / "ds"
    write_toy_split(data / "test", 1, seed=0)
    return data


MALFORMED_META = [
    ("a list", "[1]", "a JSON list"),
    ("targets a number", '{"targets": 3}', "'targets' is not a list"),
    ("a target not an object", '{"targets": [1]}', "'targets' is not a list of objects"),
    ("area a string", '{"targets": [{"area_goal_px": "big"}]}', "'area_goal_px'"),
    ("kind a list", '{"targets": [{"kind": ["door"]}]}', "'kind'"),
    ("nested too deep", "[" * 100000 + "]" * 100000, "unreadable meta"),
]


@pytest.mark.parametrize("text,problem", [m[1:] for m in MALFORMED_META], ids=[m[0] for m in MALFORMED_META])
def test_malformed_meta_is_an_input_error(tiny_model, one_sample, capsys, text, problem):
    meta = one_sample / "test" / "meta" / "000000.json"
    meta.write_text(text)
    code, err = run(capsys, "eval", "--model", tiny_model, "--data", one_sample)
    assert code == 2
    assert err[-1:] and str(meta) in err[-1] and problem in err[-1], err


def test_report_onto_a_file_is_refused_before_the_work(tiny_model, one_sample, tmp_path, capsys):
    report = tmp_path / "report.md"
    report.write_text("mine\n")
    code, err = run(capsys, "eval", "--model", tiny_model, "--data", one_sample, "--out", report)
    assert code == 2
    one_line(err, str(report), "not a folder")
    assert report.read_text() == "mine\n"


# --- make-dataset: resuming another dataset, the seed ------------------------------------------

@pytest.fixture
def sim():
    from rtd_edge.sim import GENERATOR_VERSION, make_dataset

    return GENERATOR_VERSION, make_dataset


def finished_sample(out: Path, split: str, index: int, **meta) -> None:
    (out / split / "meta").mkdir(parents=True, exist_ok=True)
    (out / split / "meta" / f"{index:06d}.json").write_text(json.dumps({"split": split, "index": index, **meta}))


def test_resuming_with_another_seed_is_refused(sim, tmp_path):
    version, make_dataset = sim
    out = tmp_path / "ds"
    finished_sample(out, "train", 0, generator_version=version, seed=0)
    with pytest.raises(InputError, match=r"000000\.json: made by another run \(seed 0 there, 1 now\)"):
        make_dataset(out, {"train": 1}, seed=1, workers=1)


def test_resuming_another_generator_version_is_refused(sim, tmp_path):
    version, make_dataset = sim
    out = tmp_path / "ds"
    finished_sample(out, "train", 0, generator_version="0.0.1", seed=0)
    with pytest.raises(InputError, match=rf"generator_version '0.0.1' there, '{version}' now"):
        make_dataset(out, {"train": 1}, seed=0, workers=1)


def test_resuming_another_image_size_is_refused(sim, tmp_path):
    version, make_dataset = sim
    out = tmp_path / "ds"
    finished_sample(out, "train", 0, generator_version=version, seed=0)
    (out / "dataset.json").write_text(json.dumps({"generator_version": version, "seed": 0, "image_size": [64, 64]}))
    with pytest.raises(InputError, match=r"dataset\.json: made by another run \(image_size \[64, 64\] there"):
        make_dataset(out, {"train": 1}, seed=0, workers=1)


def test_samples_beyond_the_counts_are_refused(sim, tmp_path):
    version, make_dataset = sim
    out = tmp_path / "ds"
    for i in range(3):
        finished_sample(out, "valid", i, generator_version=version, seed=0)
    with pytest.raises(InputError, match=r"valid: 2 sample\(s\) beyond the 1 asked for \(from 000001\)"):
        make_dataset(out, {"valid": 1}, seed=0, workers=1)


def test_a_negative_seed_is_refused_before_any_folder(sim, tmp_path, capsys):
    out = tmp_path / "ds"
    code, err = run(capsys, "make-dataset", "-o", out, "--train", "1", "--valid", "0", "--test", "0", "--seed", "-1")
    assert code == 2
    one_line(err, str(out), "--seed")
    assert not out.exists()


# --- OpenVINO: the reason of a failure -------------------------------------------------------

@pytest.fixture
def openvino():
    import openvino

    return openvino


def test_openvino_read_failure_gives_its_reason(openvino, tmp_path):
    from rtd_edge.runtime.backends.openvino import open_model

    path = tmp_path / "junk.onnx"
    path.write_bytes(b"junk" * 10)
    with pytest.raises(InputError, match="Unable to read the model") as caught:
        open_model(path, 1)
    assert "Exception from" not in str(caught.value)


def test_openvino_compile_failure_gives_its_reason(openvino, tiny_model, monkeypatch):
    from rtd_edge.runtime.backends import openvino as backend

    real = backend.shared_core()

    class FailingCore:   # the shared Core, but compiling fails (no second Core: see shared_core)
        def read_model(self, *args):
            return real.read_model(*args)

        def compile_model(self, *args, **kwargs):
            raise RuntimeError("Exception from src/inference/src/cpp/core.cpp:1:\nout of plugin memory\n")

    monkeypatch.setattr(backend, "shared_core", FailingCore)
    with pytest.raises(RuntimeFailure, match=r"could not compile the model \(out of plugin memory\)"):
        backend.open_model(tiny_model, 1)


def test_openvino_inference_failure_gives_its_reason(openvino):
    from rtd_edge.runtime.backends.openvino import _CompiledGraph

    class Request:
        def infer(self, feeds, share_inputs=False):
            raise RuntimeError("Exception from src/inference/src/cpp/infer_request.cpp:2:\nwrong input shape\n")

    class Compiled:
        def create_infer_request(self):
            return Request()

    with pytest.raises(RuntimeFailure, match=r"inference failed \(wrong input shape\)"):
        _CompiledGraph(Compiled(), ["out"], "m.onnx")({})


# --- a deleted working directory ----------------------------------------------------------------

@pytest.mark.parametrize("command", [["infer", "GOAL", "CUR", "-o", "/dev/shm/never.png"],
                                     ["export", "small", "-o", "/dev/shm/never.onnx"]])
def test_a_deleted_working_directory_is_one_line(tmp_path, command):
    from rtd_edge.model.contract import reference_pair

    goal, cur = (str(p) for p in reference_pair())
    args = [goal if a == "GOAL" else cur if a == "CUR" else a for a in command]
    gone = tmp_path / "gone"
    gone.mkdir()
    script = ("import os, sys; os.chdir(sys.argv[1]); os.rmdir(sys.argv[1]); import rtd_edge.cli; "
              "sys.exit(rtd_edge.cli.main(sys.argv[2:]))")
    result = subprocess.run([sys.executable, "-c", script, str(gone), *args], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        f"rtd-edge {command[0]}: error: the working directory no longer exists (it was deleted); cd to a folder "
        "that exists and rerun"]
    assert not os.path.exists(args[-1])


# --- a stop signal to the whole process group, data-loading workers included ---------------------

def all_pids() -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir() if p.name.isdigit()]


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def loader_workers(pid: int) -> list[int]:
    """The processes ``pid`` forked (its DataLoader workers)."""
    children = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in children.read_text().split()] if children.exists() else []


@pytest.mark.parametrize("stop, code, word", [("SIGTERM", 143, "terminated"), ("SIGINT", 130, "interrupted")])
def test_stopping_train_and_its_loader_workers_together_is_a_clean_stop(toy_dataset, tmp_path, stop, code, word):
    import signal
    import time

    train = subprocess.Popen(
        [sys.executable, "-m", "rtd_edge", "train", "--data", str(toy_dataset), "--out", str(tmp_path / "run"),
         "--variant", "small", "--recipe", "cpu", "--size", "64", "--epochs", "1000", "--batch-size", "2",
         "--workers", "1"], stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "run" / "log.jsonl").exists() or not loader_workers(train.pid):   # mid-epoch
            assert train.poll() is None and time.monotonic() < deadline, train.stderr.read()
            time.sleep(0.01)
        os.killpg(train.pid, getattr(signal, stop))   # as Ctrl-C or `kill -- -PGID` do: every process of the run
        try:
            _, err = train.communicate(timeout=60)
        except subprocess.TimeoutExpired as timeout:
            raise AssertionError(f"train did not stop within 60 s of {stop}: {timeout.stderr}") from None
    finally:   # a run that did not stop is not left behind
        if train.poll() is None:
            os.killpg(train.pid, signal.SIGKILL)
            train.wait()
    assert train.returncode == code and err.strip().splitlines() == [f"rtd-edge train: {word}"], err
    assert not any(f"--out {tmp_path / 'run'}" in cmdline(pid) for pid in all_pids()), "a worker outlived the run"
