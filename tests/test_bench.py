"""``rtd-edge bench``: the JSON it promises, and the eager comparison (figures are not asserted: they are measured)."""

import json

import pytest

import rtd_edge.cli
from rtd_edge.runtime import BACKENDS

FIELDS = {"name", "backend", "precision", "threads", "p50_ms", "p90_ms", "p99_ms", "mean_ms", "pairs_per_s"}


def test_bench_of_a_checkpoint_runs_onnxruntime_and_eager(tiny_checkpoint, tmp_path, capsys):
    # The tiny network: the rows and fields are what is tested; .ci/run benches the paper-size fixture.
    out = tmp_path / "b.json"
    code = rtd_edge.cli.main(["bench", "--model", str(tiny_checkpoint), "--runs", "2", "--warmup", "1",
                              "--threads", "2", "--json", str(out)])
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
    table = capsys.readouterr().out
    assert "/18ms" in table and "pytorch eager" in table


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


def test_the_table_names_each_rows_thread_count_and_aligns_long_names():
    from rtd_edge.benchmarks.latency import Result, table
    from rtd_edge.runtime.timing import Stats
    from rtd_edge.runtime.cpu import physical_cores

    stats = Stats(10.0, 11.0, 12.0, 10.5, 100.0, 5)
    rows = [Result("paper openvino float32, goal cached, a long name", "openvino", "float32", None, stats, stats,
                   default=True, model="paper"),
            Result("small onnxruntime float32", "onnxruntime", "float32", 2, stats, stats, model="small")]
    lines = table(rows).splitlines()
    assert len({len(line) for line in lines[:1] + lines[2:4]}) == 1        # header and rows align
    threads_column = [line.split()[-10] for line in lines[2:4]]    # nine numeric columns follow thr
    assert threads_column == [str(physical_cores() or "-"), "2"] and "all" not in lines[2]


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_the_profile_says_where_the_time_goes(cached_model, backend):
    from rtd_edge.benchmarks.profile import markdown, profile, profile_openvino

    per_op, per_node = (profile_openvino if backend == "openvino" else profile)(str(cached_model), 1, 2)
    assert per_op and per_node and all(ms > 0 for ms in per_op.values())
    assert sum(per_op.values()) == pytest.approx(sum(per_node.values()))
    assert list(per_op.values()) == sorted(per_op.values(), reverse=True)
    assert any("Conv" in op for op in per_op), per_op
    assert markdown(per_node, 3, "node").count("\n") == 5          # header, rule, three nodes, the total
