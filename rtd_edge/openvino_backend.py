"""A second backend, OpenVINO (extra ``[openvino]``): the same ONNX file on OpenVINO's CPU plugin.

Measured on this machine's CPU (AMX), 2 threads, fixture weights: float32 99 ms, like ONNX
Runtime; bfloat16 49 ms, with 99.8 % of the mask unchanged (benchmarks/results.md). ONNX
Runtime stays the default; ``--backend openvino`` picks this one and ``--precision bf16`` its
AMX path. The pipeline (reading, preprocessing, decision, regions) is the runtime's own.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtd_edge.errors import InputError, RuntimeFailure
from rtd_edge.runtime.detector import PairDetector, check_model_file
from rtd_edge.runtime.model_info import read_model_info

PRECISIONS = {"fp32": "f32", "bf16": "bf16"}


@dataclass
class _Port:
    """What read_model_info needs of a graph input or output (as onnxruntime's NodeArg has it)."""

    name: str
    shape: list
    type: str = "tensor(float)"


def _ports(ports) -> list[_Port]:
    return [_Port(p.get_any_name(), [d.get_length() if d.is_static else None for d in p.get_partial_shape()])
            for p in ports]


class OpenVINOBackend:
    """Logits from an OpenVINO compiled model; one infer request, used under a lock (requests are not shared)."""

    def __init__(self, compiled, inputs: tuple[str, str], output: str, name: str):
        self._request = compiled.create_infer_request()
        self._lock = threading.Lock()
        self._inputs, self._output, self.name = inputs, output, name

    def __call__(self, goal: np.ndarray, current: np.ndarray) -> np.ndarray:
        if not isinstance(goal, np.ndarray):
            raise InputError(f"{self.name}: goal features need the onnxruntime backend")
        try:
            with self._lock:
                result = self._request.infer({self._inputs[0]: goal, self._inputs[1]: current})
                return np.array(result[self._output])
        except RuntimeError as err:
            raise RuntimeFailure(f"{self.name}: OpenVINO inference failed ({str(err).splitlines()[0]})") from None


def open_openvino(path: Path, threads: int | None, precision: str = "fp32") -> PairDetector:
    try:
        import openvino as ov
    except ImportError:
        raise InputError("--backend openvino needs the [openvino] extra (pip install 'rtd-edge[openvino]')") from None
    if precision not in PRECISIONS:
        raise InputError(f"--precision {precision!r}: choose from {', '.join(PRECISIONS)}")
    path = check_model_file(path)
    core = ov.Core()
    try:
        model = core.read_model(str(path))
    except RuntimeError as err:
        raise InputError(f"{path}: not an ONNX model OpenVINO can read ({str(err).splitlines()[0]})") from None
    framework = model.get_rt_info()["framework"] if "framework" in model.get_rt_info() else {}
    metadata = {key: str(value.astype(str)) for key, value in framework.items()}
    info = read_model_info(str(path), metadata, _ports(model.inputs), _ports(model.outputs))
    config = {"INFERENCE_PRECISION_HINT": PRECISIONS[precision], "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    compiled = core.compile_model(model, "CPU", config)
    backend = OpenVINOBackend(compiled, info.inputs, info.output, str(path))
    label = "bfloat16" if precision == "bf16" else info.precision
    return PairDetector(dataclasses.replace(info, precision=label), str(path), backend)
