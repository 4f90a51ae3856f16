"""README.md's Python blocks run as printed, from a folder laid out like the repository's root."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from helpers import build_goal_cache, build_model
from rtd_edge.model.files import checkpoint_path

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


def claims(block: str) -> list[str]:
    """What a block's comments say it prints (``# "..."``), as patterns: after "e.g." any number may differ."""
    found = []
    for example, text in re.findall(r'#\s*(e\.g\. )?"([^"]+)"', block):
        pattern = re.escape(text)
        found.append(re.sub(r"\d+", r"\\d+", pattern) if example else pattern)
    return found


@pytest.mark.parametrize("block", BLOCKS, ids=[f"block{i}" for i in range(1, len(BLOCKS) + 1)])
def test_readme_python_block_runs_and_prints_what_it_says(block, repository_root, capsys):
    exec(compile(block, "README.md", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    for claim in claims(block):
        assert re.search(claim, printed), (claim, printed)
    for written in re.findall(r'save_mask\("([^"]+)"', block):
        assert (repository_root / written).stat().st_size > 0


def test_the_blocks_claim_what_they_print():
    assert sum(len(claims(block)) for block in BLOCKS) >= 3
