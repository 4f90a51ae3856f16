"""The robot's install: the wheel built from this repository, in a fresh venv, base install only (no torch)."""

import subprocess
import sys
import venv
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]


def test_base_install_from_the_wheel_runs_the_bundled_model(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(ROOT)], check=True, timeout=600)
    wheel = next(wheels.glob("rtd_edge-*.whl"))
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
