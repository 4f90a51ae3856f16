"""benchmarks/table2.py: each finished run's record, and the table from the records (mean +- std over seeds)."""

import json

from rtd_edge.benchmarks import table2


def fake_record(records, network, seed, f1, miou):
    records.mkdir(exist_ok=True)
    table2.record_path(records, network, seed).write_text(json.dumps({
        "network": network, "seed": seed, "test": {"f1": f1, "miou": miou}, "cpu_s": 3600.0 * seed,
        "cpu": "AMD EPYC", "cpu_features": ["avx2"], "samples_seen": 12000, "valid_miou_best": miou + 1, "date": "2026-12-23",
        "pixel_difference": {"f1": 55.5, "miou": 13.6, "threshold": 15, "threshold_from": "valid split"}}))


def test_the_table_gives_mean_and_std_over_seeds_beside_the_papers(tmp_path):
    for seed, (f1, miou) in ((1, (70.0, 30.0)), (2, (72.0, 34.0))):
        fake_record(tmp_path, "paper", seed, f1, miou)
    fake_record(tmp_path, "no-ca", 1, 60.0, 20.0)
    (tmp_path / table2.LATENCY).write_text(json.dumps({"cpu": "AMD EPYC", "cpu_features": ["avx2"], "date": "2026-12-23",
                                                       "size": 128, "p50_ms": {"paper": 40.04},
                                                       "ran_on": {"paper": "openvino float32"}}))
    text = table2.table(tmp_path, table2.NETWORKS, [1, 2])
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ") for line in text.split("\n\n")[0].splitlines()[2:]}
    paper = rows["(iv) serial blocks, CA (the paper's network)"]
    assert paper[1:5] == ["71.0 +- 1.4", "32.0 +- 2.8", "2", "80.3 +- 0.2 / 48.6 +- 0.5"]
    assert paper[5:8] == ["25.2 M", "1.52 G", "40.0 ms (openvino float32)"]   # the paper's network at 128x128
    assert rows["CSCDNet"][7] == "-"                                  # no latency measured for it
    assert "measured on AMD EPYC (avx2), 2026-12-23, 2 threads" in text
    assert paper[-1].rstrip(" |") == "1.50"                           # CPU hours, the mean over its runs
    assert rows["(ii) serial blocks, no CA"][1:4] == ["60.0 (1 seed)", "20.0 (1 seed)", "1"]
    assert rows["CSCDNet"][1:6] == ["not run yet", "", "0", "76.8 +- 2.5 / 42.0 +- 4.4", "94.2 M"]
    assert rows["pixel difference (threshold 15, from the valid split)"][1:3] == ["55.5", "13.6"]
    assert "| paper seed 2 | AMD EPYC (avx2) | 12,000 | 35.0 | 72.0 / 34.0 | 2.00 | 2026-12-23 |" in text


def test_a_finished_run_leaves_a_record_without_this_machines_paths(tmp_path):
    data, run = tmp_path / "my-data", tmp_path / "runs" / "paper-s3"
    data.mkdir()
    (data / "dataset.json").write_text(json.dumps({"generator_version": "1.1.0", "seed": 0, "counts": {"test": 9}}))
    run.mkdir(parents=True)
    (run / "log.jsonl").write_text("".join(json.dumps({"epoch": e, "val_miou": v, "samples_seen": 800 * e,
                                                       "cpu_s": 100.0 * e}) + "\n" for e, v in ((1, 20.5), (2, 19.0))))
    (run / "test.json").write_text(json.dumps({"model": {"f1": 66.0, "miou": 25.0, "precision": 1.0},
                                               "pixel_difference": {"f1": 55.5, "miou": 13.6}}))
    table2.write_record(tmp_path / "records" / "paper-s3.json", data, run, "paper", 3)
    record = json.loads((tmp_path / "records" / "paper-s3.json").read_text())
    assert record["test"] == {"f1": 66.0, "miou": 25.0}
    assert (record["valid_miou_best"], record["samples_seen"], record["cpu_s"]) == (20.5, 1600, 200.0)
    assert record["data"] == {"folder": "my-data", "generator_version": "1.1.0", "seed": 0, "counts": {"test": 9}}
    assert record["commands"][0].startswith("rtd-edge train --data DATA --variant paper --seed 3 --recipe cpu")
    assert str(tmp_path) not in json.dumps(record)


def test_start_shows_each_run_at_its_first_step_under_both_inits(toy_dataset, tmp_path):
    fake_record(tmp_path, "small", 1, 60.0, 20.0)   # a record of the prior init's run: its best valid mIoU
    lines = table2.starting_points(toy_dataset, tmp_path, ("small",), [1, 2]).splitlines()
    seed1 = lines[2].strip("| ").split(" | ")
    assert seed1[0] == "small seed 1" and seed1[2] == "-" and seed1[4] == "21.0"
    assert seed1[3].endswith(", 0.06")                   # the prior: p(changed) 0.06 on average at the start
    assert not lines[3].split(" | ")[1].endswith(", 0.06")   # the reference's init: a seed's own lean


def test_page_refreshes_each_generated_block_by_its_markers_arguments_and_keeps_the_text(tmp_path):
    fake_record(tmp_path, "no-ca", 1, 60.0, 20.0)
    page = (f"Written by hand.\n<!-- table2 page: table --networks no-ca --records {tmp_path} -->\nold table\n"
            "<!-- table2 page: end -->\nMore by hand.\n"
            "<!-- table2 page: start --networks no-ca --seeds 1 -->\nold start\n<!-- table2 page: end -->\n")
    new = table2.refresh_page(page, data=None)
    assert new == page.replace("old table\n", table2.table(tmp_path, ("no-ca",), [1, 2]) + "\n")
    assert "| (ii) serial blocks, no CA | 60.0 (1 seed) | 20.0 (1 seed) | 1 |" in new
    assert "old start" in new                 # a start block needs the valid split: kept without --data
    assert table2.refresh_page(new, data=None) == new
