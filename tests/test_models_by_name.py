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
from rtd_edge.model import contract
from rtd_edge.model import files as model_files
from rtd_edge.errors import InputError
from rtd_edge.runtime import auto, backends
from rtd_edge.runtime.cpu import SPEED_FEATURES, cpu_features, physical_cores

from helpers import build_goal_cache, build_model


@pytest.fixture
def bundled_package(tmp_path, monkeypatch):
    """A package folder holding tiny 'paper' and 'small' models (with goal caches) in the bundled layout."""
    package = tmp_path / "package"
    (package / "bundled").mkdir(parents=True)
    for stem in ("paper", "small"):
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
    assert backends.open_detector("paper", 1).name == str(bundled_package / "paper.onnx")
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
    code, out, err = run(capsys, "infer", goal, current, "--model", "small", "--json", tmp_path / "r.json",
                         "--threshold", 0.5)
    assert code == 0 and out.startswith("0 regions") and " by small on " in out, err
    report = json.loads((tmp_path / "r.json").read_text())
    assert (report["model_name"], report["decision"], report["threshold"]) == ("small", "threshold", 0.5)
    code, out, err = run(capsys, "eval", "--model", "paper", "--data", toy_dataset, "--json", tmp_path / "e.json")
    assert code == 0 and "rtd-edge: paper" in out and "bundled default" not in out, err
    assert json.loads((tmp_path / "e.json").read_text())["model_name"] == "paper"
    code, out, err = run(capsys, "eval", "--data", toy_dataset)
    assert code == 0 and f"rtd-edge: {model_files.DEFAULT_MODEL_NAME}" in out, err


@pytest.mark.parametrize("command", ["infer", "eval", "bench", "ros", "info"])
def test_every_model_option_names_the_bundled_models(command, capsys):
    with pytest.raises(SystemExit):
        rtd_edge.cli.main([command, "--help"])
    names = ", ".join(model_files.BUNDLED_MODELS)
    assert f"bundled model by name ({names})" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("command", [["infer", "g.png", "c.png", "--model", "big"], ["info", "big"],
                                     ["export", "big", "-o", "big.onnx"]])
def test_a_missing_model_by_name_names_the_bundled_ones(command, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for image in ("g.png", "c.png"):
        cv2.imwrite(image, np.zeros((8, 8, 3), np.uint8))
    assert rtd_edge.cli.main(command) == 2
    what = "checkpoint file" if command[0] == "export" else "model file"
    assert capsys.readouterr().err.strip().endswith(f"big: no such {what}, nor a bundled model (by name: small, paper)")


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
    body = lines[start + 2: start + 2 + len(report["results"])]
    assert body and all(len(line) == len(lines[start]) for line in body)
    assert max(map(len, lines)) <= 110


def test_bench_of_one_bundled_model_names_its_rows_as_bench_of_all(bundled_package, tmp_path, capsys):
    reports, goal = {}, tmp_path / "g.png"
    cv2.imwrite(str(goal), np.full((64, 64, 3), 90, np.uint8))
    for model in (), ("--model", "small"):
        out = tmp_path / "b.json"
        code, _, err = run(capsys, "bench", *model, goal, goal, "--runs", 1, "--warmup", 0, "--threads", 1,
                           "--json", out)
        assert code == 0, err
        reports[model] = [r["name"] for r in json.loads(out.read_text())["results"]]
    assert reports[("--model", "small")] == [name for name in reports[()] if name.startswith("small ")]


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
    monkeypatch.setattr(auto.Measurement, "quiet", property(lambda self: True))   # whatever this machine's load
    first = auto.auto_choice(tiny_model, 1)
    assert first.how == "measured" and (first.backend, first.precision) in auto.candidates()
    assert set(first.timings_ms) == {f"{b} {p}" for b, p in auto.candidates()}
    fastest = min(first.timings_ms, key=lambda name: sum(first.timings_ms[name]))
    assert fastest == f"{first.backend} {first.precision}"
    monkeypatch.setattr(auto, "measure", lambda *a: pytest.fail("measured again"))
    second = auto.auto_choice(tiny_model, 1)
    assert second.how == "cached" and (second.backend, second.precision) == (first.backend, first.precision)
    assert "auto runs" in second.reason() and str(measured) in second.reason()


def test_a_second_start_waits_for_the_first_measurement_and_reads_its_choice(measured, tiny_model, monkeypatch,
                                                                          capfd):
    import fcntl
    import threading
    import time

    monkeypatch.setattr(auto.Measurement, "quiet", property(lambda self: True))
    cache = Path(auto.auto_choice(tiny_model, 1).cache_file)
    settled = cache.read_bytes()
    cache.unlink()   # as if the first process were still measuring: the lock held, nothing written yet
    with open(cache.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        monkeypatch.setattr(auto, "measure", lambda *a: pytest.fail("measured beside the first"))
        second = []
        waiter = threading.Thread(target=lambda: second.append(auto.auto_choice(tiny_model, 1)))
        waiter.start()
        time.sleep(0.5)
        assert waiter.is_alive() and not second
        cache.write_bytes(settled)   # the first process's choice, written before it lets go
    waiter.join(timeout=30)
    assert second and second[0].how == "cached"
    assert "waiting for another process's backend measurement" in capfd.readouterr().err


def test_a_cache_that_cannot_be_kept_says_each_start_measures_again(tiny_model, tmp_path, monkeypatch, capsys):
    (tmp_path / "a_file").write_text("")
    monkeypatch.setenv("RTD_EDGE_AUTO", "measure")
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path / "a_file" / "cache"))   # under a file: never a folder
    choice = auto.auto_choice(tiny_model, 1)
    assert choice.how == "measured"
    err = capsys.readouterr().err
    assert "warning: cannot keep the backend choice in" in err and "each start measures again" in err, err


class ScriptedTimings:
    """Fake timings for auto's measurement, one start after another: each start's p50 per candidate (pair and goal
    cached alike) and the share of the CPUs other processes take meanwhile, on a fake clock of CPU readings."""

    def __init__(self, monkeypatch, starts):
        from rtd_edge.runtime import timing

        self.starts, self.clock = list(starts), 0.0
        monkeypatch.setattr(timing, "time_interleaved", self.time_interleaved)
        monkeypatch.setattr(timing, "read_cpu_times", self.read_cpu_times)
        self.busy_s = self.share = 0.0

    def time_interleaved(self, calls, runs, warmup, rounds):
        from rtd_edge.runtime.timing import Stats

        if not self.starts:
            pytest.fail("measured again")
        p50_ms, self.share = self.starts.pop(0)
        self.clock += 10.0                     # the measurement's 10 s of wall clock, others busy for their share
        self.busy_s += 10.0 * 2 * self.share + 10.0
        return [Stats(p50_ms[i // 2], p50_ms[i // 2] * 1.1, p50_ms[i // 2] * 1.2, p50_ms[i // 2], 1, runs)
                for i in range(len(calls))]

    def read_cpu_times(self):
        from rtd_edge.runtime.timing import CpuTimes

        return CpuTimes(busy_s=self.busy_s, own_s=self.clock, wall_s=self.clock, cpus=2)


@pytest.fixture
def two_candidates(measured, monkeypatch):
    """ONNX Runtime float32 and OpenVINO float32 (the fixed rule's), in that order, whatever this CPU computes."""
    native = {"openvino": ("float32",), "onnxruntime": ("float32",)}
    monkeypatch.setattr(backends.Backend, "native_precisions", lambda self: native[self.name])
    assert auto.candidates() == [("onnxruntime", "float32"), ("openvino", "float32")]
    assert auto.fixed_rule() == ("openvino", "float32")


def test_a_busy_first_start_cannot_spoil_the_choice(two_candidates, tiny_model, monkeypatch, capsys):
    # A robot's first start while it boots: others take 90 % of the CPUs and ONNX Runtime looks twice as fast;
    # the next start is quiet and OpenVINO is the faster by 1.7x; then the choice stands.
    ScriptedTimings(monkeypatch, [((10.0, 20.0), 0.9), ((10.0, 6.0), 0.05)])
    busy = auto.auto_choice(tiny_model, 1)
    assert (busy.backend, busy.provisional, busy.measurements) == ("onnxruntime", True, 1)
    assert "provisional, other processes took 90% of the CPUs" in busy.reason()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "choosing a backend for tiny.onnx on this CPU, once: about " in err
    quiet = auto.auto_choice(tiny_model, 1)
    assert (quiet.backend, quiet.provisional, quiet.measurements) == ("openvino", False, 2)
    assert "again, the last measurement having run on busy CPUs (2 of 3)" in capsys.readouterr().err
    later = auto.auto_choice(tiny_model, 1)                   # measured no more: ScriptedTimings has no start left
    assert (later.how, later.backend, later.provisional) == ("cached", "openvino", False)
    assert capsys.readouterr().err == ""


def test_busy_starts_keep_the_quietest_then_stop_until_asked(two_candidates, tiny_model, monkeypatch, capsys):
    # Three busy starts (the rule's OpenVINO slower by less than the clear margin in the second, the quietest),
    # then none; bench --auto measures on demand.
    ScriptedTimings(monkeypatch, [((10.0, 20.0), 0.9), ((10.0, 12.0), 0.5), ((10.0, 30.0), 0.95),
                                  ((10.0, 6.0), 0.0)])
    choices = [auto.auto_choice(tiny_model, 1) for _ in range(4)]
    assert [c.backend for c in choices] == ["onnxruntime", "openvino", "openvino", "openvino"]
    assert [c.how for c in choices] == ["measured"] * 3 + ["cached"] and choices[-1].provisional
    assert choices[2].others_share == pytest.approx(0.5)
    assert "the fixed rule, onnxruntime float32 being faster by less than 1.5x" in choices[-1].reason()
    assert "rtd-edge bench --auto measures again" in choices[-1].reason()
    assert capsys.readouterr().err.count("choosing a backend") == 3
    asked = auto.auto_choice(tiny_model, 1, remeasure=True)
    assert (asked.backend, asked.provisional, asked.measurements) == ("openvino", False, 1)
    assert "again, as asked" in capsys.readouterr().err


def test_a_measurement_is_busy_by_the_others_share_or_uneven_by_its_spread():
    timings = {"onnxruntime float32": [10.0, 8.0], "openvino float32": [12.0, 10.0]}
    rule = ("openvino", "float32")
    assert auto.Measurement(timings, 0.05, 1.2).pick(rule) == "onnxruntime float32"     # quiet: the fastest
    assert not auto.Measurement(timings, 0.05, 2.0).quiet                              # uneven
    assert auto.Measurement(timings, 0.6, 1.2).pick(rule) == "openvino float32"        # busy: the rule, 1.2x
    assert auto.Measurement(timings, None, 1.2).quiet                                  # load unknown: its spread


def test_others_share_reads_proc_stat_against_the_process_own_time(tmp_path):
    from rtd_edge.runtime.timing import CpuTimes, others_share, read_cpu_times

    before, after = CpuTimes(10.0, 1.0, 100.0, 2), CpuTimes(12.0, 2.0, 101.0, 2)
    assert others_share(before, after) == pytest.approx(0.5)      # 2 s busy, 1 s of it ours, over 2 CPU-seconds
    assert others_share(before, before) is None and others_share(None, after) is None
    stat = tmp_path / "stat"
    cpu = min(os.sched_getaffinity(0))
    stat.write_text(f"cpu  1 1 1 1 1 1 1 1 0 0\ncpu{cpu} 100 20 30 5000 7 1 2 40 0 0\ncpu9999 9 9 9 9 9 9 9 9 0 0\n")
    reading = read_cpu_times(str(stat))
    assert reading.busy_s == pytest.approx(193 / os.sysconf("SC_CLK_TCK")) and reading.own_s > 0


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
    files = sorted(measured.iterdir(), key=lambda f: f.suffix)
    assert [f.suffix for f in files] == [".json", ".lock"]   # no temporary left; the lock they took turns with
    assert json.loads(files[0].read_text())["format"] == auto.FORMAT


def test_auto_imports_no_torch(tiny_model, torch_blocked_env, tmp_path):
    env = {**torch_blocked_env, "RTD_EDGE_AUTO": "measure", "RTD_EDGE_CACHE": str(tmp_path / "cache")}
    code = "import sys; from rtd_edge.runtime import open_detector; print(open_detector(sys.argv[1], 1).runs_on)"
    result = subprocess.run([sys.executable, "-c", code, str(tiny_model)], env=env, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


# --- a checkpoint at its own size; export's default output ------------------------------------------

def test_a_checkpoint_runs_at_the_size_it_was_trained_at(tmp_path):
    import torch

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.model.config import RTDConfig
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

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.model.config import RTDConfig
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
    # OpenVINO named, its precision left to auto: the fastest that runs the graph
    assert backends.open_detector(alone, 1, "openvino").runs_on == "openvino int8"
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
