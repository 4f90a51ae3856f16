"""A full disk is named as such: the file that could not be written and why, exit 2, and folder-mode
infer stops at the first output it cannot write (a full disk fails every pair after it alike).

Each command runs in a private mount namespace on a tmpfs that is already full (a real ENOSPC,
not a mock); that needs root, as on the machines this project's CI runs on.
"""

import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

pytestmark = [pytest.mark.slow,   # the slow tier: pytest --slow, scripts/test.sh
              pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"),
                                 reason="mounting a full tmpfs needs root and unshare")]

# A 2 MiB tmpfs on "$0", filled up to "$1" KiB of free space, then the command.
FILL = ('mount -t tmpfs -o size=2m tmpfs "$0" && head -c $((2048 - $1))K /dev/zero > "$0/fill" 2>/dev/null; '
        'shift; exec "$@"')


def on_full_disk(folder, *command, free_kib: int = 0) -> subprocess.CompletedProcess:
    """``rtd-edge COMMAND`` with ``folder`` a file system of ``free_kib`` KiB free (seen by this command alone)."""
    folder.mkdir(exist_ok=True)
    args = ["unshare", "-m", "--propagation", "private", "sh", "-c", FILL, str(folder), str(free_kib),
            sys.executable, "-m", "rtd_edge", *map(str, command)]
    return subprocess.run(args, capture_output=True, text=True, timeout=300)


def full_disk_error(result, target) -> str:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and "internal error" not in lines[0], lines
    assert "No space left on device" in lines[0] and str(target) in lines[0], lines[0]
    return lines[0]


def test_train_on_a_full_disk_names_the_file(tmp_path, toy_dataset):
    full = tmp_path / "full"
    result = on_full_disk(full, "train", "--data", toy_dataset, "--out", full / "run", "--variant", "small",
                          "--recipe", "cpu", "--size", "64", "--epochs", "1", "--batch-size", "2", "--workers", "0",
                          "--max-train-samples", "2", "--max-val-samples", "2", "--stop-after-steps", "1",
                          free_kib=200)   # room for the run folder, not for the state (megabytes)
    assert ".pt: cannot write" in full_disk_error(result, full / "run")   # a checkpoint, by torch.save


def test_export_on_a_full_disk_names_the_file(tmp_path, tiny_checkpoint):
    full = tmp_path / "full"
    result = on_full_disk(full, "export", tiny_checkpoint, "-o", full / "m.onnx")
    full_disk_error(result, full / "m.onnx")


def test_folder_mode_infer_stops_at_the_first_output_a_full_disk_refuses(tmp_path, tiny_model):
    goal, current = tmp_path / "goal", tmp_path / "current"
    goal.mkdir(), current.mkdir()
    rng = np.random.default_rng(0)
    for i in range(30):
        for folder in (goal, current):
            cv2.imwrite(str(folder / f"{i:02d}.png"), rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
    full = tmp_path / "full"
    result = on_full_disk(full, "infer", goal, current, "--model", tiny_model, "-o", full / "masks")
    line = full_disk_error(result, full / "masks")
    assert "stopped after 0 of 30 pairs" in line   # one line, not 30 warnings
