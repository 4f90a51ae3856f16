"""The robot's install: the wheel built from this repository, in a fresh venv, base install only (no torch)."""

import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import cv2
import pytest

pytestmark = pytest.mark.slow   # the slow tier: pytest --slow, scripts/test.sh

ROOT = Path(__file__).resolve().parents[1]


def test_base_install_from_the_wheel_runs_the_bundled_model(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(ROOT)], check=True, timeout=600)
    wheel = next(wheels.glob("rtd_edge-*.whl"))
    with zipfile.ZipFile(wheel) as archive:
        models = {Path(i.filename).name: i.file_size for i in archive.infolist() if "/bundled/" in i.filename}
    # both bundled models' graphs (paper: int8 pair graph and the float goal-caching graphs; small: its
    # float graphs) and their weight maps (each checkpoint rebuilt from its graphs, for a torch user),
    # no torch weights, each weight once (the pair graphs make theirs from the goal-caching graphs'):
    # the wheel within 60 MB
    assert sorted(models) == ["paper.detect.onnx", "paper.goal.onnx", "paper.onnx", "paper.weights.json",
                              "small.detect.onnx", "small.goal.onnx", "small.onnx", "small.weights.json"]
    assert wheel.stat().st_size <= 60_000_000, wheel.stat().st_size
    env_dir = tmp_path / "robot"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", str(wheel)],
                   check=True, timeout=900)
    no_torch = subprocess.run([str(python), "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0, "the base install pulled in torch"
    examples = sorted((ROOT / "examples").glob("*goal*.png")), sorted((ROOT / "examples").glob("*cur*.png"))
    mask = tmp_path / "mask.png"
    done = subprocess.run([str(env_dir / "bin" / "rtd-edge"), "infer", str(examples[0][0]), str(examples[1][0]),
                           "-o", str(mask)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    written = cv2.imread(str(mask), cv2.IMREAD_UNCHANGED)
    assert written.ndim == 2 and set(written.ravel().tolist()) <= {0, 255}
    assert "on onnxruntime float32; saved to" in done.stdout   # the default, small; no OpenVINO in the base install
    paper = subprocess.run([str(env_dir / "bin" / "rtd-edge"), "infer", str(examples[0][0]), str(examples[1][0]),
                            "--model", "paper"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert paper.returncode == 0 and "on onnxruntime int8" in paper.stdout, paper.stderr   # the paper's, by name
    # goal caching on the bundled model, torch-free: the goal encoded once, then the current lane alone
    script = ("from rtd_edge.runtime import open_detector; import sys; d = open_detector(backend='onnxruntime'); "
              "f = d.encode_goal(sys.argv[1]); r = d.detect(f, sys.argv[2]); print(r.ran_on, r.mask.shape)")
    cached = subprocess.run([str(python), "-c", script, str(examples[0][0]), str(examples[1][0])],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert cached.returncode == 0, cached.stderr
    assert cached.stdout.split()[:2] == ["onnxruntime", "float32"]
