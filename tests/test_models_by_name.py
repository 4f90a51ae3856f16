"""Bundled models by name (small, paper) wherever a model is taken; --backend auto chosen by measurement
and cached; what bench records of the machine; a checkpoint at its own input size; export's default name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import rtd_edge.cli
from rtd_edge import contract, model_files
from rtd_edge.errors import InputError
from rtd_edge.runtime import auto, backends
from rtd_edge.runtime.cpu import SPEED_FEATURES, cpu_features, physical_cores

from helpers import build_goal_cache, build_model


@pytest.fixture
def bundled_package(tmp_path, monkeypatch):
    """A package folder holding tiny 'paper' and 'small' models (with goal caches) in the bundled layout."""
    package = tmp_path / "package"
    (package / "bundled").mkdir(parents=True)
    for stem in ("default", "small"):
        path = build_model(package / "bundled" / f"{stem}.onnx")
        build_goal_cache(path)
    monkeypatch.setattr(model_files.resources, "files", lambda name: package if name == "rtd_edge" else None)
    return package / "bundled"


def run(capsys, *args):
    code = rtd_edge.cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_a_name_opens_the_bundled_model_and_a_path_opens_a_file(bundled_package, tmp_path, monkeypatch):
    assert backends.open_detector("small", 1).name == str(bundled_package / "small.onnx")
    assert backends.open_detector("paper", 1).name == str(bundled_package / "default.onnx")
    assert backends.open_detector(None, 1).name == str(model_files.default_model_path())
    # A file called like a bundled model is reached by its path.
    monkeypatch.chdir(tmp_path)
    build_model(tmp_path / "small")
    assert model_files.model_path("./small") == Path("small") and model_files.model_path("small") != Path("small")


def test_infer_and_eval_take_a_name(bundled_package, tmp_path, capsys, toy_dataset):
    goal, current = tmp_path / "g.png", tmp_path / "c.png"
    image = np.full((64, 64, 3), 90, np.uint8)
    cv2.imwrite(str(goal), image)
    cv2.imwrite(str(current), image)
    code, out, err = run(capsys, "infer", goal, current, "--model", "small")
    assert code == 0 and out.startswith("0 regions"), err
    code, out, err = run(capsys, "eval", "--model", "paper", "--data", toy_dataset)
    assert code == 0, err


def test_a_name_this_install_lacks_is_a_usage_error(bundled_package, capsys):
    (bundled_package / "small.onnx").unlink()
    with pytest.raises(SystemExit) as exit_info:
        rtd_edge.cli.main(["info", "small"])
    assert exit_info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "the bundled small model (bundled/small.onnx) is not in this install" in last


def test_info_without_a_model_describes_each_bundled_one(bundled_package, tmp_path, capsys):
    code, out, err = run(capsys, "info")
    assert code == 0, err
    assert out.count("bundled model   ") == 2 and f"{model_files.DEFAULT_MODEL_NAME} (the default)" in out
    code, out, _ = run(capsys, "info", "--json", "-")
    assert set(json.loads(out)) == {"small", "paper"}
    assert run(capsys, "info", "--json", tmp_path / "all.json")[0] == 0
    assert json.loads((tmp_path / "all.json").read_text()) == json.loads(out)


def test_bench_times_every_bundled_model_and_names_it(bundled_package, tmp_path, capsys):
    out, goal = tmp_path / "b.json", tmp_path / "g.png"
    cv2.imwrite(str(goal), np.full((64, 64, 3), 90, np.uint8))
    code, table, err = run(capsys, "bench", goal, goal, "--runs", 1, "--warmup", 0, "--threads", 1, "--json", out)
    assert code == 0, err
    report = json.loads(out.read_text())
    assert {r["model"] for r in report["results"]} == {"small", "paper"}
    for model in ("small", "paper"):
        rows = [r for r in report["results"] if r["model"] == model]
        assert sum(r["default"] for r in rows) >= 1 and all(r["name"].startswith(model + " ") for r in rows)
    assert set(report["auto"]) == {"small", "paper"} and "small: auto runs " in table
    machine = report["machine"]
    assert set(machine["features"]) <= set(SPEED_FEATURES) and machine["physical_cores"] >= 1
    # Column widths come from the contents: every row of the table is as long as its header.
    lines = table.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("configuration"))
    body = [line for line in lines[start + 2:] if line and not line.startswith(("times in ms", "small:", "paper:"))]
    assert body and all(len(line) == len(lines[start]) for line in body)


def test_cpu_features_and_cores_come_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nphysical id\t: 0\ncore id\t\t: 0\nflags\t\t: fpu sse avx2 avx512f amx_tile\n\n"
                    "processor\t: 1\nphysical id\t: 0\ncore id\t\t: 0\nflags\t\t: fpu sse avx2 avx512f amx_tile\n")
    assert cpu_features(str(info)) == ["avx2", "avx512f", "amx_tile"]
    if set(os.sched_getaffinity(0)) >= {0, 1}:
        assert physical_cores(str(info)) == 1          # two logical CPUs of one core
    assert physical_cores() is None or physical_cores() >= 1


# --- --backend auto by measurement ----------------------------------------------------------------

@pytest.fixture
def measured(monkeypatch, tmp_path):
    """auto measures (not the suite's fixed rule) into a cache folder of its own."""
    monkeypatch.setenv("RTD_EDGE_AUTO", "measure")
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_auto_measures_once_then_reads_its_cache(measured, tiny_model, monkeypatch):
    first = auto.auto_choice(tiny_model, 1)
    assert first.how == "measured" and (first.backend, first.precision) in auto.candidates()
    assert set(first.timings_ms) == {f"{b} {p}" for b, p in auto.candidates()}
    fastest = min(first.timings_ms, key=lambda name: sum(first.timings_ms[name]))
    assert fastest == f"{first.backend} {first.precision}"
    monkeypatch.setattr(auto, "measure", lambda *a: pytest.fail("measured again"))
    second = auto.auto_choice(tiny_model, 1)
    assert second.how == "cached" and (second.backend, second.precision) == (first.backend, first.precision)
    assert "auto runs" in second.reason() and str(measured) in second.reason()


def test_a_corrupt_cache_is_measured_again_and_replaced(measured, tiny_model):
    choice = auto.auto_choice(tiny_model, 1)
    Path(choice.cache_file).write_text("{not json")
    again = auto.auto_choice(tiny_model, 1)
    assert again.how == "measured"
    assert json.loads(Path(again.cache_file).read_text())["backend"] == again.backend


def test_the_cache_is_per_model_content_not_per_path(measured, tmp_path):
    a = build_model(tmp_path / "a.onnx")
    key = auto.cache_key(a, 1)
    build_model(tmp_path / "a.onnx", graph="channel0")          # other bytes under the same name
    assert auto.cache_key(a, 1) != key
    assert auto.cache_key(a, 2) != auto.cache_key(a, 1)


def test_the_fixed_rule_is_one_variable_away(monkeypatch, tiny_model, tmp_path):
    monkeypatch.setenv("RTD_EDGE_AUTO", "rule")
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path / "cache"))
    choice = auto.auto_choice(tiny_model, 1)
    assert choice.how in ("rule", "only") and not (tmp_path / "cache").exists()
    assert (choice.backend, choice.precision) == auto.fixed_rule()


def test_two_processes_measuring_at_once_both_leave_a_whole_cache(measured, tiny_model):
    code = ("import sys; from pathlib import Path; from rtd_edge.runtime.auto import auto_choice; "
            "print(auto_choice(Path(sys.argv[1]), 1).backend)")
    env = {**os.environ, "RTD_EDGE_AUTO": "measure", "RTD_EDGE_CACHE": str(measured)}
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tiny_model)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), results
    files = list(measured.iterdir())
    assert len(files) == 1 and json.loads(files[0].read_text())["format"] == auto.FORMAT   # no temporary left


def test_auto_imports_no_torch(tiny_model, torch_blocked_env, tmp_path):
    env = {**torch_blocked_env, "RTD_EDGE_AUTO": "measure", "RTD_EDGE_CACHE": str(tmp_path / "cache")}
    code = "import sys; from rtd_edge.runtime import open_detector; print(open_detector(sys.argv[1], 1).runs_on)"
    result = subprocess.run([sys.executable, "-c", code, str(tiny_model)], env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


# --- a checkpoint at its own size; export's default output ------------------------------------------

def test_a_checkpoint_runs_at_the_size_it_was_trained_at(tmp_path):
    import torch

    from rtd_edge.checkpoint import save_checkpoint
    from rtd_edge.config import RTDConfig
    from rtd_edge.network import RTDNet

    torch.manual_seed(0)
    path = tmp_path / "c.pt"
    save_checkpoint(path, RTDNet(RTDConfig.for_variant("small", input_size=(128, 128))))
    detector = backends.open_detector(path, 1)
    assert detector.info.input_size == (128, 128)
    result = detector.detect(np.zeros((200, 300, 3), np.uint8), np.zeros((200, 300, 3), np.uint8))
    assert result.probability.shape == (128, 128) and result.mask.shape == (200, 300)


def test_export_without_o_never_replaces_a_file(tmp_path, capsys):
    import torch

    from rtd_edge.checkpoint import save_checkpoint
    from rtd_edge.config import RTDConfig
    from rtd_edge.network import RTDNet

    torch.manual_seed(0)
    ckpt = tmp_path / "c.pt"
    save_checkpoint(ckpt, RTDNet(RTDConfig.for_variant("small", input_size=(64, 64))))
    existing = tmp_path / "c.onnx"
    existing.write_bytes(b"precious")
    code, _, err = run(capsys, "export", ckpt)
    assert code == 2 and "c.onnx: exists; pass -o" in err
    assert existing.read_bytes() == b"precious"


@pytest.mark.parametrize("how", ["rule", "measure"])
def test_auto_skips_what_cannot_run_the_graph(monkeypatch, make_model, tmp_path, capsys, how):
    """An int8 graph alone (export --int8's) on a CPU with native bfloat16: OpenVINO's bfloat16 mode cannot run it,
    so auto runs it on what can, in infer and info alike."""
    monkeypatch.setenv("RTD_EDGE_AUTO", how)
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path / "cache"))
    native = {"openvino": ("bfloat16", "float32"), "onnxruntime": ("float32",)}
    monkeypatch.setattr(backends.Backend, "native_precisions", lambda self: native[self.name])
    alone = make_model("one.int8.onnx", meta={"precision": "int8"})
    assert ("openvino", "bfloat16") in auto.candidates()
    choice = auto.auto_choice(alone, 1)
    assert (choice.backend, choice.precision) != ("openvino", "bfloat16")
    if how == "rule":
        assert (choice.backend, choice.precision) == ("openvino", "float32")
    assert backends.open_detector(alone, 1).runs_on in ("openvino int8", "onnxruntime int8")
    assert rtd_edge.cli.main(["infer", *map(str, contract.reference_pair()), "--model", str(alone)]) == 0
    assert rtd_edge.cli.main(["info", str(alone)]) == 0
    with pytest.raises(InputError, match="cannot run an int8 graph"):   # asked for, it is refused
        backends.open_detector(alone, 1, "openvino", "bfloat16")


@pytest.mark.parametrize("timings", ["abc", {"onnxruntime float32": "abc"}, {"onnxruntime float32": [1.0]},
                                     {"onnxruntime float32": [True, None]}, ["abc"]])
def test_a_cache_whose_timings_are_not_timings_is_measured_again(measured, tiny_model, capsys, timings):
    choice = auto.auto_choice(tiny_model, 1)
    record = json.loads(Path(choice.cache_file).read_text())
    Path(choice.cache_file).write_text(json.dumps({**record, "timings_ms": timings}))
    again = auto.auto_choice(tiny_model, 1)
    assert again.how == "measured" and "auto runs" in again.reason()
    assert rtd_edge.cli.main(["bench", "--model", str(tiny_model), "--threads", "1", "--runs", "1", "--warmup", "0"]) == 0
