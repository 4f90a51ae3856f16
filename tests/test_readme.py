"""README.md's Python blocks run as printed, from a folder laid out like the repository's root."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from conftest import build_goal_cache, build_model
from rtd_edge.model_files import checkpoint_path

ROOT = Path(__file__).resolve().parent.parent
BLOCKS = re.findall(r"^```python\n(.*?)^```$", (ROOT / "README.md").read_text(), flags=re.S | re.M)


@pytest.fixture
def repository_root(tmp_path, monkeypatch):
    """The bundled example pair under examples/, and the files the blocks name as a user's own.

    model.onnx (with its goal-caching graphs) is a tiny stand-in for an export; ckpt.pth the
    bundled small model's checkpoint (its weight map, which rebuilds it from its graphs).
    """
    (tmp_path / "examples").mkdir()
    for name in ("room_goal.png", "room_cur.png"):
        shutil.copy(ROOT / "examples" / name, tmp_path / "examples" / name)
    build_goal_cache(build_model(tmp_path / "model.onnx"))
    (tmp_path / "ckpt.pth").symlink_to(checkpoint_path("small"))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_readme_has_python_blocks():
    assert len(BLOCKS) >= 4


@pytest.mark.parametrize("block", BLOCKS, ids=[f"block{i}" for i in range(1, len(BLOCKS) + 1)])
def test_readme_python_block_runs(block, repository_root):
    exec(compile(block, "README.md", "exec"), {"__name__": "readme"})
