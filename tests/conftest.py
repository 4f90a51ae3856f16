"""Shared fixtures: tiny hand-built ONNX models that follow rtd_edge.contract, and image helpers."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from rtd_edge import contract
from rtd_edge.model_digest import write_sealed

def pytest_configure(config):
    """--backend auto by the fixed rule in the suite (tests of the measurement set RTD_EDGE_AUTO
    themselves), with any cache in a folder of the run's own, never the user's ~/.cache; exported
    to every rtd-edge process the tests start."""
    import os
    import tempfile

    os.environ["RTD_EDGE_AUTO"] = "rule"
    os.environ["RTD_EDGE_CACHE"] = tempfile.mkdtemp(prefix="rtd-edge-test-cache-")


# A pixel is "changed" when goal and current differ by more than this (normalized units, mean over
# channels): 0.1 * 128 = 12.8 grey levels.
DIFF_MARGIN = 0.1


def contract_metadata(input_size=(256, 256), changed_class=1, overrides=None) -> dict[str, str]:
    """The metadata_props an exporter writes; ``overrides`` replace keys (None drops one)."""
    props = contract.metadata_props(input_size, "{}", "0" * 64, changed_class=changed_class)
    props.update({contract.PREFIX + k: v for k, v in (overrides or {}).items()})
    return {k: v for k, v in props.items() if v is not None}


def build_model(
    path: Path,
    *,
    graph: str = "diff",
    input_size=(256, 256),
    changed_class: int = 1,
    input_names=contract.INPUT_NAMES,
    output_name=contract.OUTPUT_NAME,
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write a tiny model to ``path``.

    graph "diff":    change logit = mean over channels of |goal - current| - DIFF_MARGIN, other logit 0.
    graph "channel0": change logit = current's first input channel (tells the colour order apart).
    graph "nan":      change logit = sqrt(-1 - |goal - current|): NaN everywhere, a broken network.
    The change logit sits at index ``changed_class``.
    """
    import onnx
    from onnx import TensorProto, helper

    h, w = input_size
    goal_name, current_name = input_names
    nodes = []
    initializers = [helper.make_tensor("margin", TensorProto.FLOAT, [], [DIFF_MARGIN])]
    if graph in ("diff", "nan"):
        nodes += [
            helper.make_node("Sub", [goal_name, current_name], ["d"]),
            helper.make_node("Abs", ["d"], ["ad"]),
            helper.make_node("ReduceMean", ["ad"], ["md"], axes=[1], keepdims=1),
        ]
        if graph == "diff":
            nodes.append(helper.make_node("Sub", ["md", "margin"], ["change"]))
        else:
            initializers.append(helper.make_tensor("minus_one", TensorProto.FLOAT, [], [-1.0]))
            nodes += [
                helper.make_node("Sub", ["minus_one", "md"], ["negative"]),
                helper.make_node("Sqrt", ["negative"], ["change"]),
            ]
    elif graph == "channel0":
        initializers += [helper.make_tensor(n, TensorProto.INT64, [1], [v]) for n, v in
                         (("s0", 0), ("s1", 1), ("ax", 1))]
        # Keep goal in the graph so that both inputs exist: add goal - goal.
        nodes += [
            helper.make_node("Slice", [current_name, "s0", "s1", "ax"], ["change0"]),
            helper.make_node("Slice", [goal_name, "s0", "s1", "ax"], ["g0"]),
            helper.make_node("Sub", ["g0", "g0"], ["gz"]),
            helper.make_node("Add", ["change0", "gz"], ["change"]),
        ]
    else:
        raise ValueError(graph)
    nodes.append(helper.make_node("Sub", ["change", "change"], ["zero"]))
    order = ["zero", "change"] if changed_class == 1 else ["change", "zero"]
    nodes.append(helper.make_node("Concat", order, [output_name], axis=1))
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, h, w]) for n in input_names]
    output = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, 2, h, w])
    model = helper.make_model(
        helper.make_graph(nodes, "tiny_rtd", inputs, [output], initializers),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    model.ir_version = 8
    if metadata is None:
        metadata = contract_metadata(input_size=input_size, changed_class=changed_class)
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    write_sealed(model, path)
    return path


def build_goal_cache(model_path: Path, input_size=(256, 256)) -> tuple[Path, Path]:
    """Tiny goal-caching graphs beside a "diff" model at ``model_path`` (see contract.goal_cache_paths).

    The goal lane copies the goal into each of the four maps; detect-from-goal averages them back
    and computes the "diff" graph's logits, so a cached goal detects what the pair model does.
    """
    import onnx
    from onnx import TensorProto, helper

    h, w = input_size
    image = [1, 3, h, w]
    features = list(contract.GOAL_FEATURES)
    goal_name, current_name = contract.INPUT_NAMES
    goal_lane = helper.make_graph(
        [helper.make_node("Identity", [goal_name], [name]) for name in features], "tiny_goal_lane",
        [helper.make_tensor_value_info(goal_name, TensorProto.FLOAT, image)],
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, image) for name in features])
    detect = helper.make_graph(
        [helper.make_node("Sum", features, ["total"]),
         helper.make_node("Mul", ["total", "quarter"], ["goal"]),
         helper.make_node("Sub", ["goal", current_name], ["d"]),
         helper.make_node("Abs", ["d"], ["ad"]),
         helper.make_node("ReduceMean", ["ad"], ["md"], axes=[1], keepdims=1),
         helper.make_node("Sub", ["md", "margin"], ["change"]),
         helper.make_node("Sub", ["change", "change"], ["zero"]),
         helper.make_node("Concat", ["zero", "change"], [contract.OUTPUT_NAME], axis=1)],
        "tiny_detect_from_goal",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, image) for n in [*features, current_name]],
        [helper.make_tensor_value_info(contract.OUTPUT_NAME, TensorProto.FLOAT, [1, 2, h, w])],
        [helper.make_tensor("quarter", TensorProto.FLOAT, [], [0.25]),
         helper.make_tensor("margin", TensorProto.FLOAT, [], [DIFF_MARGIN])])
    paths = contract.goal_cache_paths(model_path)
    for graph, path in zip((goal_lane, detect), paths):
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        helper.set_model_props(model, contract_metadata(input_size=input_size))
        onnx.checker.check_model(model)
        write_sealed(model, path)
    return paths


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


def write_toy_split(split_dir: Path, n: int, seed: int) -> None:
    """n samples in the dataset layout: a textured room, one box moved; the mask covers both places."""
    import cv2

    rng = np.random.default_rng(seed)
    for folder in ("goal", "current", "mask", "meta"):
        (split_dir / folder).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        name = f"{i:06d}"
        goal = rng.integers(60, 120, size=(256, 256, 3), dtype=np.uint8)
        current = goal.copy()
        mask = np.zeros((256, 256), np.uint8)
        w, h = (int(v) for v in rng.integers(8, 40, 2))
        (x0, y0), (x1, y1) = rng.integers(0, 200, (2, 2))
        colour = rng.integers(150, 256, 3)
        goal[y0:y0 + h, x0:x0 + w] = colour
        current[y1:y1 + h, x1:x1 + w] = colour
        current[y0:y0 + h, x0:x0 + w] = goal[y0:y0 + h, x0:x0 + w] // 2 + 30
        mask[y0:y0 + h, x0:x0 + w] = mask[y1:y1 + h, x1:x1 + w] = 255
        cv2.imwrite(str(split_dir / "goal" / f"{name}.png"), goal)
        cv2.imwrite(str(split_dir / "current" / f"{name}.png"), current)
        cv2.imwrite(str(split_dir / "mask" / f"{name}.png"), mask)
        meta = {"targets": [{"kind": "object", "area_goal_px": w * h, "area_current_px": w * h,
                             "out_of_view": False}], "distractors": []}
        (split_dir / "meta" / f"{name}.json").write_text(json.dumps(meta))


@pytest.fixture(scope="session")
def toy_dataset(tmp_path_factory) -> Path:
    """train (4), valid (2) and test (3) splits of toy samples."""
    root = tmp_path_factory.mktemp("toy_dataset")
    for split, n, seed in (("train", 4, 0), ("valid", 2, 1), ("test", 3, 2)):
        write_toy_split(root / split, n, seed)
    return root


# --- shared by several test modules ------------------------------------------------------------

def tiny(variant: str):
    """A tiny configuration of ``variant``: the same code as the paper's network (or CSCDNet), a fraction of
    the time."""
    from rtd_edge.config import RTDConfig

    if variant == "cscdnet":
        return RTDConfig.for_variant(variant, input_size=(64, 64), cscdnet_width=8)
    return RTDConfig.for_variant(variant, input_size=(64, 64), embed_dims=(16, 32, 40, 64),
                                 serial_depths=(1, 1, 1, 1), fusion_dims=(16, 32, 40), bottleneck_dim=64,
                                 decoder_dims=(40, 32, 16, 16))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A checkpoint of the tiny paper-variant network (64 x 64, seed 0): quick to load and export."""
    import torch

    from rtd_edge.checkpoint import save_checkpoint
    from rtd_edge.model import RTDNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("tiny_checkpoint") / "tiny.pt"
    save_checkpoint(path, RTDNet(tiny("paper")))
    return path


@pytest.fixture(scope="session")
def tiny_cscdnet_checkpoint(tmp_path_factory) -> Path:
    """A narrow CSCDNet (width 8, 64 x 64) as a trained one stands: BatchNorm statistics of its inputs (the
    running averages over a few random batches), so its logits are of a trained network's size (a few units;
    at their random start thousands), which the export's verification tolerance is set for."""
    import torch

    from rtd_edge.checkpoint import save_checkpoint
    from rtd_edge.model import build_network

    torch.manual_seed(0)
    model = build_network(tiny("cscdnet"))
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for norm in norms:
        norm.momentum = None   # a cumulative average
    with torch.no_grad():
        model.train()
        for _ in range(3):
            model(torch.rand(4, 6, 64, 64) * 2 - 1)
    for norm in norms:
        norm.momentum = 0.1
    path = tmp_path_factory.mktemp("tiny_cscdnet") / "cscdnet.pt"
    save_checkpoint(path, model.eval(), {"variant": "cscdnet"})
    return path


def export_goal_cached(folder: Path, name: str, seed: int) -> Path:
    """A tiny paper-variant network (seed ``seed``) saved as NAME.pt and exported with its goal-caching
    graphs as NAME.onnx in ``folder``."""
    import torch

    import rtd_edge.cli
    from rtd_edge.checkpoint import save_checkpoint
    from rtd_edge.model import RTDNet

    torch.manual_seed(seed)
    save_checkpoint(folder / f"{name}.pt", RTDNet(tiny("paper")))
    assert rtd_edge.cli.main(["export", str(folder / f"{name}.pt"), "-o", str(folder / f"{name}.onnx"),
                              "--goal-cache"]) == 0
    return folder / f"{name}.onnx"


@pytest.fixture(scope="session")
def cached_model(tmp_path_factory):
    """A tiny paper-variant network's checkpoint (tiny.pt) exported with its goal-caching graphs (tiny.onnx)."""
    return export_goal_cached(tmp_path_factory.mktemp("goal_cache"), "tiny", seed=1)


@pytest.fixture(scope="session")
def other_cached_model(tmp_path_factory):
    """Another checkpoint of the same tiny network (other.pt, another seed) exported like ``cached_model``:
    the graphs that must not be taken for its."""
    return export_goal_cached(tmp_path_factory.mktemp("other_goal_cache"), "other", seed=2)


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
