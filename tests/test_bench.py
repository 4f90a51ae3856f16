"""``rtd-edge bench``: the JSON it promises, and the eager comparison (figures are not asserted: they are measured)."""

import json

import pytest

import rtd_edge.cli
from rtd_edge.runtime import BACKENDS

pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

FIELDS = {"name", "backend", "precision", "threads", "p50_ms", "p90_ms", "p99_ms", "mean_ms", "pairs_per_s"}


def test_bench_of_a_checkpoint_runs_onnxruntime_and_eager(tiny_checkpoint, tmp_path, capsys):
    # The tiny network: the rows and fields are what is tested; .ci/run benches the paper-size fixture.
    out = tmp_path / "b.json"
    code = rtd_edge.cli.main(["bench", "--model", str(tiny_checkpoint), "--runs", "2", "--warmup", "1",
                              "--threads", "2", "--json", str(out), "--eager"])
    assert code == 0
    report = json.loads(out.read_text())
    assert {"cpu", "logical_cpus", "onnxruntime"} <= set(report["machine"])
    backends = [r["backend"] for r in report["results"]]
    # each backend and precision: the pair, then goal cached; eager last; bfloat16 only where the CPU has it
    precisions = [p for p in ("float32", "bfloat16") if p in BACKENDS["openvino"].native_precisions()]
    rows = 2 + 2 * len(precisions)
    assert backends == ["onnxruntime"] * 2 + ["openvino"] * (rows - 2) + ["torch"]
    names = [r["name"] for r in report["results"]]
    assert all("goal cached" in n for n in names[1:rows:2]) and not any("goal cached" in n for n in names[0:rows:2])
    assert [r["precision"] for r in report["results"][2:rows]] == [p for p in precisions for _ in "pc"]
    assert [r["goal_cached"] for r in report["results"]] == [False, True] * (rows // 2) + [False]
    # auto's pair row and its goal-cached twin: OpenVINO in the CPU's best precision
    assert [r["name"] for r in report["results"] if r["default"]] == [
        r["name"] for r in report["results"] if r["backend"] == "openvino" and r["precision"] == precisions[-1]]
    for r in report["results"]:
        assert FIELDS <= set(r) and r["threads"] == 2 and r["input_size"] == [64, 64]
        assert 0 < r["inference"]["p50_ms"] and r["p50_ms"] <= r["p99_ms"]
    assert all(name.startswith(f"{tiny_checkpoint.name} ") for name in names)
    table = capsys.readouterr().out
    assert "speed-up vs paper" in table and f"{tiny_checkpoint.name} pytorch eager" in table


def test_the_eager_row_is_opt_in_and_implied_by_the_eager_requirement(tiny_checkpoint, tmp_path, capsys):
    def backends_of(*options):
        out = tmp_path / "b.json"
        assert rtd_edge.cli.main(["bench", "--model", str(tiny_checkpoint), "--runs", "1", "--warmup", "0",
                                  "--threads", "1", "--json", str(out), *options]) == 0
        return [r["backend"] for r in json.loads(out.read_text())["results"]]

    assert "torch" not in backends_of()
    assert backends_of("--require-faster-than-eager")[-1] == "torch"   # what .ci/run asks: the eager row is there
    assert "ok: every exported-model configuration" in capsys.readouterr().out


def test_bench_shows_its_progress_on_a_redirected_stderr(tiny_model, capsys):
    assert rtd_edge.cli.main(["bench", "--model", str(tiny_model), "--runs", "3", "--warmup", "0",
                              "--threads", "1"]) == 0
    err = capsys.readouterr().err.splitlines()
    opened = [line for line in err if line.startswith("rtd-edge bench: opened ")]
    assert opened and opened[0] == f"rtd-edge bench: opened {tiny_model.name} onnxruntime float32"
    assert [line.split(" timed")[0] for line in err if " timed" in line] == [
        f"rtd-edge bench: round {k} of 3" for k in (1, 2, 3)]


def test_bench_auto_measures_the_choice_again(tiny_model, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RTD_EDGE_AUTO", "measure")
    monkeypatch.setenv("RTD_EDGE_CACHE", str(tmp_path / "cache"))
    for _ in range(2):   # measured each time, the cache notwithstanding
        assert rtd_edge.cli.main(["bench", "--model", str(tiny_model), "--auto", "--threads", "1"]) == 0
        out, err = capsys.readouterr()
        assert out.startswith(f"{tiny_model.name}: auto runs ") and "measured now" in out
        assert "choosing a backend for tiny.onnx on this CPU, again, as asked" in err


def test_a_bundled_models_eager_row_runs_its_weight_map(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert rtd_edge.cli.main(["bench", "--model", "small", "--eager", "--runs", "1", "--warmup", "0",
                              "--threads", "1", "--json", str(out)]) == 0
    names = [r["name"] for r in json.loads(out.read_text())["results"]]
    assert names[0] == "small onnxruntime float32" and names[-1] == "small pytorch eager"


def test_bench_refuses_bad_counts(capsys):
    assert rtd_edge.cli.main(["bench", "--runs", "0"]) == 2
    assert "at least 1" in capsys.readouterr().err


def test_eager_requirement_needs_an_eager_row(tmp_path, tiny_model, capsys):
    code = rtd_edge.cli.main(["bench", "--model", str(tiny_model), "--runs", "1", "--require-faster-than-eager"])
    assert code == 2
    assert "needs a PyTorch eager row" in capsys.readouterr().err


def test_configurations_are_timed_in_turns():
    from rtd_edge.runtime.timing import time_interleaved

    calls = []
    stats = time_interleaved([lambda: calls.append("a"), lambda: calls.append("b")], runs=5, warmup=1, rounds=2)
    # warm-up once each, then blocks of 3 and 2 timed runs after one untimed call, each configuration in turn
    assert "".join(calls) == "ab" + "aaaabbbb" + "aaabbb"
    assert [s.runs for s in stats] == [5, 5] and all(s.p50_ms <= s.p99_ms for s in stats)


def test_the_table_fits_110_columns_and_says_why_precisions_differ():
    from rtd_edge.runtime.bench.latency import Result, table
    from rtd_edge.runtime.timing import Stats

    def row(model, backend, precision, p50, cached=False, default=False):
        stats = Stats(p50, p50 * 1.1, p50 * 1.2, p50, 1e3 / p50, 5)
        name = f"{model} {backend} {precision}" + (", goal cached" if cached else "")
        return Result(name, backend, precision, 2, stats, stats, goal_cached=cached, default=default, model=model)

    rows = [row("small", "openvino", "bfloat16", 6.0, default=True),
            row("small", "openvino", "bfloat16", 4.0, cached=True, default=True),
            row("paper", "onnxruntime", "int8", 80.0), row("paper", "onnxruntime", "float32", 50.0, cached=True),
            row("paper", "openvino", "bfloat16", 40.0, default=True),
            row("paper", "openvino", "bfloat16", 30.0, cached=True, default=True),
            row("paper", "torch", "float32", 400.0),
            # a second configuration of the same backend, in another precision: its rows pair with each other
            row("small", "openvino", "float32", 7.0), row("small", "openvino", "float32", 5.0, cached=True)]
    lines = table(rows).splitlines()
    assert max(map(len, lines)) <= 110
    assert len({len(line) for line in lines[:1] + lines[2:9]}) == 1        # header and rows align
    assert lines[0].split()[-5:] == ["paper", "vs", "eager", "vs", "GPU"] and lines[0].count("speed-up vs paper") == 1
    small = lines[2].split()
    assert small[:4] == ["small", "openvino", "bfloat16", "*"] and small[-3:] == ["6.67", "-", "3.00"]
    assert lines[6].split()[-3:] == ["1.00", "10.00", "0.45"]             # paper's auto pair row: 400 / 40, 18 / 40
    notes = " ".join(lines[2 + len(rows):])
    assert "times in ms on 2 threads" in notes
    assert "paper onnxruntime: its pair graph computes in int8, its goal-caching graphs in float32" in notes
    assert "small openvino" not in notes and "paper openvino" not in notes


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_the_profile_says_where_the_time_goes(cached_model, backend):
    from rtd_edge.benchmarks.profile import markdown, profile, profile_openvino

    per_op, per_node = (profile_openvino if backend == "openvino" else profile)(str(cached_model), 1, 2)
    assert per_op and per_node and all(ms > 0 for ms in per_op.values())
    assert sum(per_op.values()) == pytest.approx(sum(per_node.values()))
    assert list(per_op.values()) == sorted(per_op.values(), reverse=True)
    assert any("Conv" in op for op in per_op), per_op
    assert markdown(per_node, 3, "node").count("\n") == 5          # header, rule, three nodes, the total
