"""benchmarks/table2.py: the table from the runs' folders (mean +- std over seeds, the paper's figures beside)."""

import json
import shutil

from rtd_edge.benchmarks import table2


def fake_run(work, network, seed, checkpoint, f1, miou):
    run = table2.run_folder(work, network, seed)
    run.mkdir(parents=True)
    shutil.copy(checkpoint, run / "best.pt")
    (run / "log.jsonl").write_text(json.dumps({"epoch": 2, "cpu_s": 3600.0 * seed}) + "\n")
    (run / "test.json").write_text(json.dumps({
        "model": {"f1": f1, "miou": miou},
        "pixel_difference": {"f1": 55.5, "miou": 13.6, "threshold": 15, "threshold_from": "valid split"}}))


def test_the_table_gives_mean_and_std_over_seeds_beside_the_papers(tiny_checkpoint, tmp_path):
    for seed, (f1, miou) in ((1, (70.0, 30.0)), (2, (72.0, 34.0))):
        fake_run(tmp_path, "paper", seed, tiny_checkpoint, f1, miou)
    fake_run(tmp_path, "no-ca", 1, tiny_checkpoint, 60.0, 20.0)
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")
            for line in table2.table(tmp_path, table2.NETWORKS, [1, 2], latency=False).splitlines()[2:]}
    paper = rows["(iv) serial blocks, CA (the paper's network)"]
    assert paper[1:5] == ["71.0 +- 1.4", "32.0 +- 2.8", "2", "80.3 +- 0.2 / 48.6 +- 0.5"]
    assert paper[-1].rstrip(" |") == "1.50"                           # CPU hours, the mean over its runs
    assert rows["(ii) serial blocks, no CA"][1:4] == ["60.0 (1 seed)", "20.0 (1 seed)", "1"]
    assert rows["CSCDNet"][1] == "not run yet"
    assert rows["pixel difference (threshold 15, from the valid split)"][1:3] == ["55.5", "13.6"]
