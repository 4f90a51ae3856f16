"""The suite's fixtures (the helpers they are built from: helpers.py), and its set-up."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from helpers import build_model, contract_metadata, export_goal_cached, tiny, write_toy_split


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="run the slow tier too (modules marked slow: training, exports, bundles, bench, the "
                          "wheel, ROS graphs, a full disk); scripts/test.sh and CI always do")


def pytest_collection_modifyitems(config, items):
    """Without --slow, the slow tier is left out of the run (and counted as deselected, never as passed)."""
    if config.getoption("slow"):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]


def pytest_configure(config):
    """--backend auto by the fixed rule in the suite (tests of the measurement set RTD_EDGE_AUTO
    themselves), with any cache in a folder of the run's own, never the user's ~/.cache; exported
    to every rtd-edge process the tests start."""
    import os
    import tempfile

    os.environ["RTD_EDGE_AUTO"] = "rule"
    os.environ["RTD_EDGE_CACHE"] = tempfile.mkdtemp(prefix="rtd-edge-test-cache-")


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    """The contract's default model: 256 x 256, BGR, x / 128 - 1, class 1 = changed."""
    return build_model(tmp_path_factory.mktemp("models") / "tiny.onnx")


@pytest.fixture
def make_model(tmp_path):
    """make_model(name, meta={key: value or None}, **build_model options) -> path of a variant model."""

    def make(name="variant.onnx", meta=None, **options):
        if meta is not None:
            options["metadata"] = contract_metadata(
                input_size=options.get("input_size", (256, 256)),
                changed_class=options.get("changed_class", 1),
                overrides=meta,
            )
        return build_model(tmp_path / name, **options)

    return make


@pytest.fixture
def scene():
    """A 256 x 256 goal and a current image with two moved boxes; returns (goal, current, boxes).

    Boxes are (x, y, w, h). The goal is textured so that nothing else differs.
    """
    rng = np.random.default_rng(0)
    goal = rng.integers(60, 120, size=(256, 256, 3), dtype=np.uint8)
    current = goal.copy()
    boxes = [(40, 50, 30, 20), (200, 180, 10, 12)]
    for x, y, w, h in boxes:
        current[y:y + h, x:x + w] = 250
    return goal, current, boxes


@pytest.fixture
def torch_blocked_env(tmp_path) -> dict:
    """Environment for a subprocess in which ``import torch`` fails, as on a robot's base install."""
    import os

    blocker = tmp_path / "torch-blocker" / "torch"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('torch is blocked in this test')\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocker.parent), os.environ.get("PYTHONPATH", "")])}


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory) -> Path:
    """train (4), valid (2) and test (3) splits of toy samples."""
    root = tmp_path_factory.mktemp("toy_dataset")
    for split, n, seed in (("train", 4, 0), ("valid", 2, 1), ("test", 3, 2)):
        write_toy_split(root / split, n, seed)
    return root


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A checkpoint of the tiny paper-variant network (64 x 64, seed 0): quick to load and export."""
    import torch

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network import RTDNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny_checkpoint") / "tiny.pt"
    save_checkpoint(path, RTDNet(tiny("paper")))
    return path


@pytest.fixture(scope="session")
def tiny_cscdnet_checkpoint(tmp_path_factory) -> Path:
    """A narrow CSCDNet (width 8, 64 x 64) as a trained one stands (settle_batch_norms)."""
    import torch

    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network import build_network, settle_batch_norms

    torch.manual_seed(0)
    model = settle_batch_norms(build_network(tiny("cscdnet")))
    path = tmp_path_factory.mktemp("tiny_cscdnet") / "cscdnet.pt"
    save_checkpoint(path, model, {"variant": "cscdnet"})
    return path


@pytest.fixture(scope="session")
def cached_model(tmp_path_factory):
    """A tiny paper-variant network's checkpoint (tiny.pt) exported with its goal-caching graphs (tiny.onnx)."""
    return export_goal_cached(tmp_path_factory.mktemp("goal_cache"), "tiny", seed=1)


@pytest.fixture(scope="session")
def other_cached_model(cached_model, tmp_path_factory):
    """``cached_model``'s three graphs as another checkpoint's export (other.onnx): their metadata names another
    source checkpoint (what the checks read), sealed again as an export seals it. The graphs that must not be
    taken for its; a second export would give the same, at half a minute."""
    import hashlib

    import onnx

    from rtd_edge.model import contract
    from rtd_edge.model.digest import write_sealed

    folder = tmp_path_factory.mktemp("other_goal_cache")
    for suffix in (".onnx", ".goal.onnx", ".detect.onnx"):
        model = onnx.load(str(cached_model.with_suffix(suffix)))
        for prop in model.metadata_props:
            if prop.key == contract.PREFIX + "source_sha256":
                prop.value = hashlib.sha256(b"another checkpoint").hexdigest()
        write_sealed(model, folder / f"other{suffix}")
    return folder / "other.onnx"


@pytest.fixture(scope="session")
def authors_checkpoint(tmp_path_factory) -> Path:
    """The seeded checkpoint, saved as the authors save theirs: torch.save(state_dict)."""
    import torch

    from reference_fixture import build_authors_state_dict

    path = tmp_path_factory.mktemp("authors") / "ckpt.pth"
    torch.save(build_authors_state_dict(), path)
    return path


@pytest.fixture
def cli(capsys):
    """cli(*args) -> (exit code, stdout, stderr) of ``rtd-edge infer ARGS`` in this process."""

    import rtd_edge.cli

    def run(*args):
        code = rtd_edge.cli.main(["infer", *map(str, args)])
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture
def pair(tmp_path, scene):
    """goal.png (256 x 256) and current.png (512 x 512, so the mask must be resized back to it).

    Each current pixel is doubled, so shrinking it to the model's 256 x 256 gives the scene back exactly.
    """
    goal, current, _ = scene
    cv2.imwrite(str(tmp_path / "goal.png"), goal)
    cv2.imwrite(str(tmp_path / "current.png"), cv2.resize(current, (512, 512), interpolation=cv2.INTER_NEAREST))
    return tmp_path / "goal.png", tmp_path / "current.png"


@pytest.fixture
def folders(tmp_path, scene):
    """goals/ and currents/ with pairs a and b, one unpaired file on each side and a non-image."""
    goal, current, _ = scene
    goals, currents = tmp_path / "goals", tmp_path / "currents"
    goals.mkdir()
    currents.mkdir()
    for name in ("a.png", "b.png", "only_goal.png"):
        cv2.imwrite(str(goals / name), goal)
    for name in ("a.png", "b.png", "only_current.png"):
        cv2.imwrite(str(currents / name), current)
    (goals / "notes.txt").write_text("not an image")
    return goals, currents
