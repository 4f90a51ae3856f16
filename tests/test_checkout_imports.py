"""A source checkout imports as the package installs: rtd_edge.runtime, .export and .benchmarks are
the top-level folders, with no install's help (python run in the repository root finds the
checkout's rtd_edge/ first, ahead of any installed one)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"rtd_edge.runtime": "runtime", "rtd_edge.export": "export", "rtd_edge.benchmarks": "benchmarks"}

# The dev venv's editable install maps the three folders with a finder of its own; without it
# only the checkout itself can make them importable.
IMPORT_WITHOUT_THE_INSTALL = f"""
import importlib, sys
sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
import rtd_edge
print(rtd_edge.__file__)
for name in {list(FOLDERS)!r}:
    print(importlib.import_module(name).__file__)
"""


def test_the_checkout_maps_the_top_level_folders_into_the_package():
    run = subprocess.run([sys.executable, "-c", IMPORT_WITHOUT_THE_INSTALL], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    package, *files = [Path(line) for line in run.stdout.splitlines()]
    # An installed rtd_edge found first would not be the checkout's, whatever its subpackages.
    assert package == ROOT / "rtd_edge" / "__init__.py"
    for name, file in zip(FOLDERS, files):
        assert file == ROOT / FOLDERS[name] / "__init__.py", name
