"""Helpers the test modules and conftest.py share: tiny hand-built ONNX models that follow
rtd_edge.model.contract, tiny network configurations, toy dataset splits. Fixtures live in conftest.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtd_edge.model import contract
from rtd_edge.model.digest import write_sealed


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
    graph "endless":  "diff" after a Loop of 2^62 trips (in native code for good): a backend that never returns.
    graph "outsized": the mean difference plus zeros of [1, 2, 4h, 4w] (ConstantOfShape) while the output is
                      declared [1, 2, h, w]: logits 16 times what the contract allows, from a few hundred bytes.
    graph "outsized_late": the same with inputs of symbolic size: no backend knows the logits' shape before
                      it runs the graph.
    graph "outsized_by_value": the same, fixed inputs, the zeros' size computed from the goal's values
                      (0 x its maximum + 4h): only running the graph tells it.
    The change logit sits at index ``changed_class``.
    """
    import onnx
    from onnx import TensorProto, helper

    h, w = input_size
    goal_name, current_name = input_names
    nodes = []
    initializers = [helper.make_tensor("margin", TensorProto.FLOAT, [], [DIFF_MARGIN])]
    if graph in ("diff", "nan", "endless"):
        nodes += [
            helper.make_node("Sub", [goal_name, current_name], ["d"]),
            helper.make_node("Abs", ["d"], ["ad"]),
            helper.make_node("ReduceMean", ["ad"], ["md"], axes=[1], keepdims=1),
        ]
        if graph == "diff":
            nodes.append(helper.make_node("Sub", ["md", "margin"], ["change"]))
        elif graph == "endless":
            nodes += endless_loop("md", "looped")
            nodes.append(helper.make_node("Sub", ["looped", "margin"], ["change"]))
        else:
            initializers.append(helper.make_tensor("minus_one", TensorProto.FLOAT, [], [-1.0]))
            nodes += [
                helper.make_node("Sub", ["minus_one", "md"], ["negative"]),
                helper.make_node("Sqrt", ["negative"], ["change"]),
            ]
    elif graph in ("outsized", "outsized_late"):   # the shape computed from the goal's
        initializers += [helper.make_tensor("times", TensorProto.INT64, [4], [1, 1, 4, 4]),
                         helper.make_tensor("less", TensorProto.INT64, [4], [0, 1, 0, 0])]
        nodes += [
            helper.make_node("Shape", [goal_name], ["goal_shape"]),                    # [1, 3, h, w]
            helper.make_node("Mul", ["goal_shape", "times"], ["wide_shape"]),
            helper.make_node("Sub", ["wide_shape", "less"], ["big_shape"]),             # [1, 2, 4h, 4w]
            helper.make_node("ConstantOfShape", ["big_shape"], ["zeros"]),
            helper.make_node("Sub", [goal_name, current_name], ["d"]),
            helper.make_node("ReduceMean", ["d"], ["md"], axes=[1, 2, 3], keepdims=1),
            helper.make_node("Add", ["zeros", "md"], [output_name]),
        ]
    elif graph == "outsized_by_value":
        initializers += [helper.make_tensor("nothing", TensorProto.FLOAT, [], [0.0]),
                         helper.make_tensor("side", TensorProto.FLOAT, [], [4.0 * h]),
                         helper.make_tensor("head", TensorProto.INT64, [2], [1, 2]),
                         helper.make_tensor("one", TensorProto.INT64, [1], [1])]
        nodes += [
            helper.make_node("ReduceMax", [goal_name], ["top"], keepdims=0),
            helper.make_node("Mul", ["top", "nothing"], ["zero_top"]),
            helper.make_node("Add", ["zero_top", "side"], ["side_f"]),
            helper.make_node("Cast", ["side_f"], ["side_i"], to=TensorProto.INT64),
            helper.make_node("Reshape", ["side_i", "one"], ["side_1"]),
            helper.make_node("Concat", ["head", "side_1", "side_1"], ["big_shape"], axis=0),   # [1, 2, 4h, 4h]
            helper.make_node("ConstantOfShape", ["big_shape"], ["zeros"]),
            helper.make_node("Sub", [goal_name, current_name], ["d"]),
            helper.make_node("ReduceMean", ["d"], ["md"], axes=[1, 2, 3], keepdims=1),
            helper.make_node("Add", ["zeros", "md"], [output_name]),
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
    if not graph.startswith("outsized"):   # their output is made above
        nodes.append(helper.make_node("Sub", ["change", "change"], ["zero"]))
        order = ["zero", "change"] if changed_class == 1 else ["change", "zero"]
        nodes.append(helper.make_node("Concat", order, [output_name], axis=1))
    sizes = ["height", "width"] if graph == "outsized_late" else [h, w]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 3, *sizes]) for n in input_names]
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


def endless_loop(value: str, out: str) -> list:
    """Nodes giving ``out`` = ``value`` after a Loop of 2^62 trips that adds 0 to it each trip (the value
    comes from the inputs, so no optimizer folds the loop away)."""
    from onnx import TensorProto, helper

    body = helper.make_graph(
        [helper.make_node("Identity", ["cond"], ["cond_out"]), helper.make_node("Add", ["v", "zero"], ["v_out"])],
        "trip", [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                 helper.make_tensor_value_info("cond", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("v", TensorProto.FLOAT, None)],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("v_out", TensorProto.FLOAT, None)],
        [helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])])
    return [helper.make_node("Constant", [], ["trips"], value=helper.make_tensor("t", TensorProto.INT64, [], [2 ** 62])),
            helper.make_node("Constant", [], ["go"], value=helper.make_tensor("g", TensorProto.BOOL, [], [True])),
            helper.make_node("Loop", ["trips", "go", value], [out], body=body)]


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


def tiny(variant: str):
    """A tiny configuration of ``variant``: the same code as the paper's network (or CSCDNet), a fraction of
    the time."""
    from rtd_edge.model.config import RTDConfig

    if variant == "cscdnet":
        return RTDConfig.for_variant(variant, input_size=(64, 64), cscdnet_width=8)
    return RTDConfig.for_variant(variant, input_size=(64, 64), embed_dims=(16, 32, 40, 64),
                                 serial_depths=(1, 1, 1, 1), fusion_dims=(16, 32, 40), bottleneck_dim=64,
                                 decoder_dims=(40, 32, 16, 16))


def export_goal_cached(folder: Path, name: str, seed: int) -> Path:
    """A tiny paper-variant network (seed ``seed``) saved as NAME.pt and exported with its goal-caching
    graphs as NAME.onnx in ``folder``."""
    import torch

    import rtd_edge.cli
    from rtd_edge.network.checkpoint import save_checkpoint
    from rtd_edge.network import RTDNet

    torch.manual_seed(seed)
    save_checkpoint(folder / f"{name}.pt", RTDNet(tiny("paper")))
    assert rtd_edge.cli.main(["export", str(folder / f"{name}.pt"), "-o", str(folder / f"{name}.onnx"),
                              "--goal-cache"]) == 0
    return folder / f"{name}.onnx"
