"""The sweep behind --min-difference's default (python -m rtd_edge.benchmarks.min_difference): its table."""

from __future__ import annotations

import json

from rtd_edge.benchmarks import min_difference


def test_the_sweep_gives_eval_figures_per_value(toy_dataset, tiny_model, tmp_path, capsys):
    out = tmp_path / "sweep.json"
    min_difference.main(["--model", str(tiny_model), "--backend", "onnxruntime", "--data", str(toy_dataset),
                         "--values", "0", "12", "255", "--json", str(out)])
    rows = json.loads(out.read_text())["results"][str(toy_dataset)]["rows"]
    assert [r["min_difference"] for r in rows] == [0, 12, 255]
    assert all(r["identical_pairs"] == 4 for r in rows)          # 2 valid samples, goal and current each
    # nothing differs by 255 grey levels after a blur: every region goes, and with it the changed pairs' mIoU
    assert rows[0]["changed_miou"] > 0 and rows[2]["changed_miou"] == 0
    assert rows[2]["identical_with_region"] == 0
    printed = capsys.readouterr().out
    assert "| --min-difference | changed pairs mIoU / F1 |" in printed and "| 255 |" in printed


def test_the_cost_is_timed_beside_detect(tiny_model, capsys):
    min_difference.main(["--model", str(tiny_model), "--backend", "onnxruntime", "--cost", "--runs", "3"])
    printed = capsys.readouterr().out
    assert "| drop_alike_regions |" in printed and "check on / off:" in printed
