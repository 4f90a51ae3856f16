"""The training-speed benchmark times the training code's own step and writes its JSON."""

import json

from rtd_edge.benchmarks import train_speed


def test_the_benchmark_writes_one_row_per_size_and_configuration(tmp_path):
    out = tmp_path / "speed.json"
    assert train_speed.main(["--sizes", "32", "--batch", "2", "--blocks", "2", "--steps", "1",
                             "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [(r["size"], r["configuration"]) for r in rows] == [(32, c) for c in train_speed.CONFIGURATIONS]
    for r in rows:
        assert r["batch"] == 2 and r["threads"] == 2 and r["ms_per_sample"] > 0
        assert len(r["blocks_ms_per_sample"]) == 2


def test_the_baseline_differs_from_the_current_code_only_in_its_depthwise_precision():
    baseline, current = (train_speed.Configuration(name, 32, 2) for name in ("baseline", "paper"))
    flags = lambda c: {m.autocast_float32 for m in c.model.modules() if hasattr(m, "autocast_float32")}  # noqa: E731
    assert flags(baseline) == {False} and flags(current) == {True}
    assert baseline.model.cfg == current.model.cfg
