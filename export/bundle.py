"""The bundled model's layout: what each backend needs from one checkpoint, within the wheel's budget.

    NAME.onnx         int8 pair graph: ONNX Runtime's fastest exact-enough path (or, with
                      ``pair="float"``, the float pair graph in float16 storage: the small model,
                      whose int8 graph is no faster on CPUs without VNNI); it stores none of the
                      weights the two graphs below hold, only how each of its own is made from one
                      of theirs (rtd_edge/model/shared_weights.py)
    NAME.goal.onnx    float goal lane          } float graphs with float16 storage: goal caching on both
    NAME.detect.onnx  float detect-from-goal   } backends, and OpenVINO's pair path (the two chained)
    NAME.weights.json the weight map: the checkpoint, rebuilt exactly from the two graphs' weights
                      (rtd_edge/network/weight_map.py), so no .pt copy of them ships

Each weight is stored once, in the goal-caching graphs. Float16 storage halves the float graphs'
bytes; both backends cast the weights back to float32 once, when they load the graph, so inference
runs in float32 as before. The weights the bundle is made from are float16 already (``save_checkpoint(half=True)``),
and only weights that float16 holds exactly are stored so: the storage changes no logit. The
exporter's per-node debug records (source stack traces) are dropped: the runtime never reads them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from rtd_edge.model import contract
from rtd_edge.model.files import weight_map_path
from rtd_edge.errors import RuntimeFailure
from rtd_edge.export.verify import MAX_LOGIT_DIFF
from rtd_edge.model.digest import verify_model, write_sealed
from rtd_edge.model.protobuf import ELEMENT_TYPES, Initializer, read_onnx
from rtd_edge.model.shared_weights import COPY, FLOAT32, KINDS, QUANTIZE, SHARED_KEY, complete_model, derive

# Initializers smaller than this stay float32: scalars and shape-like constants are not worth a Cast node.
MIN_FLOAT16_ELEMENTS = 16


def drop_debug_records(model: onnx.ModelProto) -> None:
    """Remove what torch's exporter records on each node for debugging (stack traces, module paths):
    nothing a runtime reads, and it changes no computation."""
    for node in model.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""


def compact(path: Path) -> None:
    """``path`` rewritten in place without its debug records."""
    model = onnx.load(str(path))
    drop_debug_records(model)
    write_sealed(model, path)


def float16_storage(source: Path, target: Path) -> int:
    """Write ``source`` to ``target`` with its float32 weights stored as float16, each behind a Cast
    back to float32, so that the graph computes in float32 as before. Only weights that float16 holds
    exactly are converted (the checkpoint's, stored in float16 already); those the export computed
    beyond it stay float32. Returns the weights converted."""
    model = onnx.load(str(source))
    graph = model.graph
    casts, kept = [], []
    for init in graph.initializer:
        if init.data_type != TensorProto.FLOAT or int(np.prod(init.dims)) < MIN_FLOAT16_ELEMENTS:
            kept.append(init)
            continue
        weights = numpy_helper.to_array(init)
        half = weights.astype(np.float16)
        if not np.array_equal(half.astype(np.float32), weights):   # e.g. a BatchNorm folded into its conv
            kept.append(init)
            continue
        stored = numpy_helper.from_array(half, init.name + "_float16")
        kept.append(stored)
        casts.append(helper.make_node("Cast", [stored.name], [init.name], to=TensorProto.FLOAT,
                                      name=init.name + "_to_float32"))
    del graph.initializer[:]
    graph.initializer.extend(kept)
    nodes = [*casts, *graph.node]   # the casts first: the graph stays topologically sorted
    del graph.node[:]
    graph.node.extend(nodes)
    drop_debug_records(model)
    onnx.checker.check_model(model)
    write_sealed(model, target)
    return len(casts)


def share_weights(pair: Path, goal_cache: tuple[Path, Path]) -> int:
    """Rewrite the pair graph ``pair`` without the weights its goal-caching graphs hold: each one that one
    of theirs makes (the same bytes, cast to float32, or quantized with the pair graph's own scale and zero
    point: rtd_edge/model/shared_weights.py) is left out and named in the recipe entry. The rewritten graph is
    completed as a backend completes it and checked bit for bit against the original. Returns the bytes
    left out."""
    model = onnx.load(str(pair))
    graph = model.graph
    # raw_data throughout, as the runtime's reader takes them (a zero point may come as int32_data)
    own = {init.name: numpy_helper.from_array(numpy_helper.to_array(init), init.name) for init in graph.initializer}
    readable = {name: Initializer(name, ELEMENT_TYPES[t.data_type], tuple(t.dims), t.raw_data)
                for name, t in own.items() if ELEMENT_TYPES.get(t.data_type) in KINDS}
    graphs = {role: read_onnx(path).initializers for role, path in zip(contract.GOAL_CACHE_ROLES, goal_cache)}
    by_shape: dict[tuple, list] = {}
    for role, tensors in graphs.items():
        for tensor in (t for t in tensors.values() if t.dtype in KINDS):
            by_shape.setdefault(tensor.shape, []).append((role, tensor.name))
    dequantized = {node.input[0]: node for node in graph.node if node.op_type == "DequantizeLinear"}
    quantization = {name for node in dequantized.values() for name in node.input[1:]}   # read when completing
    kept, recipe, left_out = [], [], 0
    for name, tensor in own.items():
        wanted = readable.get(name)
        small = wanted is None or np.prod(wanted.shape) < MIN_FLOAT16_ELEMENTS   # not worth an entry
        for role, source in [] if small or name in quantization else by_shape.get(wanted.shape, []):
            entry = _recipe_entry(wanted, role, source, dequantized.get(name))
            if entry is not None and derive(entry, graphs, readable) == wanted:
                recipe.append(entry)
                left_out += len(wanted.raw)
                break
        else:
            kept.append(tensor)
    del graph.initializer[:]
    graph.initializer.extend(kept)
    digests = {role: verify_model(path) for role, path in zip(contract.GOAL_CACHE_ROLES, goal_cache)}
    helper.set_model_props(model, {**{p.key: p.value for p in model.metadata_props},
                                   SHARED_KEY: json.dumps({**digests, "tensors": recipe}, separators=(",", ":"))})
    write_sealed(model, pair)
    def contents(tensors) -> dict:
        return {t.name: (t.data_type, tuple(t.dims), numpy_helper.to_array(t).tobytes()) for t in tensors}

    completed = onnx.load_from_string(complete_model(pair, goal_cache).source)
    if contents(completed.graph.initializer) != contents(own.values()):
        raise RuntimeFailure(f"{pair}: the pair graph completed from its goal-caching graphs is not the one exported; "
                             "nothing written")
    return left_out


def _recipe_entry(wanted: Initializer, role: str, source: str, dequantize) -> list | None:
    """The recipe entry that would make ``wanted`` from the ``role`` graph's ``source`` (None: none would):
    an integer weight by its DequantizeLinear's scale and zero point, a float one as it is or cast."""
    if wanted.dtype in ("int8", "uint8"):
        if dequantize is None or len(dequantize.input) < 3:
            return None
        axis = next((a.i for a in dequantize.attribute if a.name == "axis"), 1)
        return [wanted.name, role, source, QUANTIZE, wanted.dtype, dequantize.input[1], dequantize.input[2], axis]
    return [wanted.name, role, source, FLOAT32 if wanted.dtype == "float" else COPY]


def check_goal_cache_pair(reference: tuple[Path, Path], candidate: tuple[Path, Path],
                          pairs: dict[str, tuple[np.ndarray, np.ndarray]], name: str) -> float:
    """Max |logit difference| of the candidate goal-caching graphs against the reference ones, over
    ``pairs``; RuntimeFailure above the export's tolerance."""
    from rtd_edge.runtime.backends.onnxruntime import open_session, session_goal_cache

    def sessions(graphs: tuple[Path, Path]):
        return session_goal_cache(*(open_session(p) for p in graphs))

    def logits(cache, goal: np.ndarray, current: np.ndarray) -> np.ndarray:
        return cache.logits(cache.goal_lane({contract.INPUT_NAMES[0]: goal}), contract.INPUT_NAMES[1], current)

    reference, candidate = sessions(reference), sessions(candidate)   # opened once, for every pair
    return within_tolerance(max(float(np.abs(logits(reference, g, c) - logits(candidate, g, c)).max())
                                for g, c in pairs.values()), name)


def check_pair(reference: Path, candidate: Path, pairs: dict[str, tuple[np.ndarray, np.ndarray]], name: str) -> float:
    """Max |logit difference| of the candidate pair graph against the reference over ``pairs``, as above."""
    from rtd_edge.runtime.backends.onnxruntime import open_session

    graphs = open_session(reference), open_session(candidate)

    def logits(session, goal: np.ndarray, current: np.ndarray) -> np.ndarray:
        return session.run([contract.OUTPUT_NAME], dict(zip(contract.INPUT_NAMES, (goal, current))))[0]

    return within_tolerance(max(float(np.abs(logits(graphs[0], g, c) - logits(graphs[1], g, c)).max())
                                for g, c in pairs.values()), name)


def within_tolerance(diff: float, name: str) -> float:
    """``diff``, the largest logit change float16 storage made; RuntimeFailure above the export's tolerance."""
    if diff > MAX_LOGIT_DIFF:
        raise RuntimeFailure(f"{name}: float16 storage changes the logits by {diff:.2e} "
                             f"(more than {MAX_LOGIT_DIFF:g}); nothing written")
    return diff


def export_bundle(checkpoint: Path, output: Path, calib: Path | None, calib_samples: int, *,
                  opset: int, size: int | None = None, fuse: bool = True, pair: str = "int8", log=print):
    """Write the bundle layout at ``output``: verified float export, int8 calibration of the pair graph
    (``pair="float"``: float16 storage of it instead), float16 storage of the goal-caching graphs and the
    weight map that rebuilds the checkpoint from them (checked bit for bit), all four files committed
    together or none.

    Calibration reads the float graph's contract through the runtime, so it preprocesses as the robot does.
    Returns (export report, int8 report or None, float16 storage's max logit difference).
    """
    import tempfile

    from rtd_edge.export.onnx_export import export_onnx
    from rtd_edge.export.quantize import quantize_int8
    from rtd_edge.export.verify import verification_pairs
    from rtd_edge.files.outputs import OutputSet, atomic_path
    from rtd_edge.runtime import read_model_file

    # One set for all: the scratch float graphs too, so that a caller's open set cannot hold them back.
    with tempfile.TemporaryDirectory(prefix="rtd-bundle-") as scratch, OutputSet() as staged:
        float_path = Path(scratch) / "float.onnx"
        report = export_onnx(checkpoint, float_path, opset=opset, fuse=fuse, goal_cache=True, size=size)
        float_graph = staged.staged(float_path)
        float_cache = tuple(staged.staged(p) for p in contract.goal_cache_paths(float_path))
        info = read_model_file(float_graph)
        pairs = verification_pairs(info.input_size)
        if pair == "int8":
            quant = quantize_int8(float_graph, output, calib, info, calib_samples, log=log)
            compact(staged.staged(output))
            pair_diff = 0.0
        else:
            quant = None
            with atomic_path(output) as tmp:
                float16_storage(float_graph, tmp)
            pair_diff = check_pair(float_graph, staged.staged(output), pairs, str(output))
        cache = contract.goal_cache_paths(output)
        for source, target in zip(float_cache, cache):
            with atomic_path(target) as tmp:
                float16_storage(source, tmp)
        stored = tuple(staged.staged(p) for p in cache)
        diff = check_goal_cache_pair(float_cache, stored, pairs, str(output))
        write_weight_map_of(checkpoint, stored, weight_map_path(output))
        share_weights(staged.staged(output), stored)
    return report, quant, max(diff, pair_diff)


def write_weight_map_of(checkpoint: Path, graphs: tuple[Path, Path], target: Path) -> None:
    """``target``: the weight map of ``checkpoint`` over its goal-caching ``graphs``, written only once the
    checkpoint rebuilt from it is the same, bit for bit."""
    from rtd_edge.network.weight_map import build_weight_map, rebuild, write_weight_map
    from rtd_edge.network.checkpoint import network_of, load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    weight_map = build_weight_map(network_of(ckpt, str(checkpoint)), ckpt.meta, *graphs)
    rebuild(weight_map, *graphs, source=str(target))
    write_weight_map(weight_map, target)
