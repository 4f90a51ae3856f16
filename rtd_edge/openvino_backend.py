"""A second backend, OpenVINO (extra ``[openvino]``): the same ONNX file on OpenVINO's CPU plugin.

On CPUs with AMX, bfloat16 here is the fastest path measured (figures in benchmarks/results.md).
ONNX Runtime stays the default; ``--backend openvino`` picks this one and ``--precision bf16`` its AMX path. Goal
caching works as with ONNX Runtime, from the graphs ``--goal-cache`` writes beside the model.
The pipeline (reading, preprocessing, decision, regions) is the runtime's own.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtd_edge import contract
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.model_files import check_model_file
from rtd_edge.runtime.detector import GoalCache, PairDetector, check_same_source, check_threads
from rtd_edge.runtime.model_info import read_model_info

PRECISIONS = {"fp32": "f32", "bf16": "bf16"}


def _openvino_reason(err: Exception) -> str:
    """The line of an OpenVINO error that says what went wrong: its messages open with one
    "Exception from src/...cpp:N:" line per layer it passed through."""
    return first_line(err, skip=("Exception from ",))


@dataclass
class _Port:
    """What read_model_info needs of a graph input or output (as onnxruntime's NodeArg has it)."""

    name: str
    shape: list
    type: str = "tensor(float)"


def _ports(ports) -> list[_Port]:
    return [_Port(p.get_any_name(), [d.get_length() if d.is_static else None for d in p.get_partial_shape()])
            for p in ports]


class _CompiledGraph:
    """One compiled graph with its infer request, used under a lock (a request is not shared)."""

    def __init__(self, compiled, outputs: list[str], name: str):
        self._request = compiled.create_infer_request()
        self._lock = threading.Lock()
        self._outputs, self.name = outputs, name

    def __call__(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        try:
            with self._lock:
                result = self._request.infer(feeds)
                return [np.array(result[name]) for name in self._outputs]
        except RuntimeError as err:
            raise RuntimeFailure(f"{self.name}: OpenVINO inference failed ({_openvino_reason(err)})") from None


def _read(core, path: Path):
    """(OpenVINO model, the ONNX metadata_props) of an ONNX file."""
    try:
        model = core.read_model(str(path))
    except RuntimeError as err:
        raise InputError(f"{path}: not an ONNX model OpenVINO can read ({_openvino_reason(err)})") from None
    framework = model.get_rt_info()["framework"] if "framework" in model.get_rt_info() else {}
    return model, {key: str(value.astype(str)) for key, value in framework.items()}


def open_openvino(path: Path, threads: int | None, precision: str = "fp32") -> PairDetector:
    """The pair model on OpenVINO's CPU plugin, and its goal-caching graphs where they lie beside it."""
    try:
        import openvino as ov
    except ImportError:
        raise InputError("--backend openvino needs the [openvino] extra (pip install 'rtd-edge[openvino]')") from None
    if precision not in PRECISIONS:
        raise InputError(f"--precision {precision!r}: choose from {', '.join(PRECISIONS)}")
    check_threads(threads)
    path = check_model_file(path)
    core = ov.Core()
    model, metadata = _read(core, path)
    info = read_model_info(str(path), metadata, _ports(model.inputs), _ports(model.outputs))
    config = {"INFERENCE_PRECISION_HINT": PRECISIONS[precision], "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    goal_name, current_name = info.inputs

    def compile_graph(model, outputs: list[str], graph_path: Path) -> _CompiledGraph:
        try:
            compiled = core.compile_model(model, "CPU", config)
        except RuntimeError as err:
            reason = _openvino_reason(err)
            raise RuntimeFailure(f"{graph_path}: OpenVINO could not compile the model ({reason})") from None
        return _CompiledGraph(compiled, outputs, str(graph_path))

    pair = compile_graph(model, [info.output], path)
    goal_cache = None
    goal_path, detect_path = contract.goal_cache_paths(path)
    if goal_path.is_file() and detect_path.is_file():
        graphs = []
        for sibling, outputs in ((goal_path, list(contract.GOAL_FEATURES)), (detect_path, [info.output])):
            sibling_model, sibling_metadata = _read(core, sibling)
            check_same_source(sibling, sibling_metadata, metadata, str(path))
            graphs.append(compile_graph(sibling_model, outputs, sibling))
        goal_cache = GoalCache(*graphs)
    label = "bfloat16" if precision == "bf16" else info.precision
    return PairDetector(dataclasses.replace(info, precision=label), str(path),
                        lambda goal, current: pair({goal_name: goal, current_name: current})[0], goal_cache)
