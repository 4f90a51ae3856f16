"""The OpenVINO backend (extra ``[openvino]``): the same ONNX files on OpenVINO's CPU plugin.

``--backend auto`` (the default) picks it wherever it is installed, in bfloat16 where the CPU
computes bfloat16 natively (AMX or AVX512-BF16; see ``native_precisions``). Figures are in
benchmarks/results.md.

An int8 pair graph beside float goal-caching graphs (the bundled model) answers pairs through
those two float graphs, chained: OpenVINO's bfloat16 mode cannot compile an int8 graph, and
the float graphs are faster here in float32 too. Goal caching works as with ONNX Runtime.
The pipeline (reading, preprocessing, decision, regions) is the runtime's own; the graphs take the images'
pixels and normalize them themselves, by OpenVINO's preprocessing steps (``_taking_pixels``).
"""

from __future__ import annotations

import dataclasses
import functools
import re
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtd_edge.model import contract
from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.model.digest import refuse_damaged, verify_model
from rtd_edge.model.files import check_model_file
from rtd_edge.model.protobuf import read_onnx
from rtd_edge.runtime.detector import Detector, open_goal_cache
from rtd_edge.model.contract import ModelInfo, read_model_info
from rtd_edge.model.shared_weights import SHARED_KEY, check_sources, complete_model
from rtd_edge.model.shapes import check_shapes

HINTS = {"float32": "f32", "bfloat16": "bf16"}   # OpenVINO's own words for INFERENCE_PRECISION_HINT


@functools.cache
def shared_core():
    """The process's one OpenVINO Core.

    Each Core loads a CPU plugin of its own, and each plugin swaps the calling thread's signal stack
    (sigaltstack) for one it allocates, putting back the one it found when it is unloaded. Cores
    unloaded in another order than they were made therefore leave the thread on a freed signal
    stack, and the next signal handled there (Ctrl-C, a child's exit) kills the process with
    SIGSEGV. One Core for the process's lifetime swaps once.
    """
    from rtd_edge.runtime.backends import BACKENDS

    return BACKENDS["openvino"].import_library().Core()   # its telemetry off, whichever path imports it first


def native_precisions() -> tuple[str, ...]:
    """bfloat16 first where OpenVINO's CPU plugin reports native bfloat16 (AMX, AVX512-BF16); float32
    alone elsewhere: emulated bfloat16 is many times slower than float32."""
    capabilities = shared_core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    return ("bfloat16", "float32") if "BF16" in capabilities else ("float32",)


# The lines of an OpenVINO message that say only where it was raised, one per layer it passed through.
_LOCATION = re.compile(r"(Exception from |Check '.*' failed at )\S+:\d+:?")
REASON_CHARS = 300   # a one-line error, not the frontend's whole report


def _openvino_reason(err: Exception) -> str:
    """What an OpenVINO error says went wrong, as one line: its lines after those that say where (the
    reason often comes two or three lines down: "FrontEnd API failed with ...:", then why)."""
    said = [line.strip() for line in str(err).splitlines() if line.strip() and not _LOCATION.fullmatch(line.strip())]
    return textwrap.shorten(" ".join(said), REASON_CHARS, placeholder=" ...") if said else first_line(err)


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
                # the arrays as they are, not copied into the request's own (what that saves a small
                # model: benchmarks/results.md); infer returns only when done with them
                result = self._request.infer(feeds, share_inputs=True)
                return [np.array(result[name]) for name in self._outputs]
        except RuntimeError as err:
            raise RuntimeFailure(f"{self.name}: OpenVINO inference failed ({_openvino_reason(err)})") from None


def _taking_pixels(model, info: ModelInfo):
    """``model`` with each of its image inputs taking uint8 [1, h, w, 3] pixels (Detector.prepare): OpenVINO's
    preprocessing steps cast them to float32, times the contract's scale, plus its offset, and put the
    channels first. It saves numpy's float32 copy of both images and OpenVINO's own layout change of that
    copy (benchmarks/results.md). normalize_pixels does the same operations in the same order, but OpenVINO
    fuses the multiply and the add into one rounding: the same values where the scale is a power of two, as
    every rtd-edge export's is (1/128), else within one rounding of the product."""
    from openvino import Layout, Type, opset13   # imported by shared_core already, its telemetry off
    from openvino.preprocess import PrePostProcessor

    steps = PrePostProcessor(model)
    scale, offset = np.float32(info.scale), np.float32(info.offset)
    for name in {port.get_any_name() for port in model.inputs} & set(info.inputs):
        step = steps.input(name)
        step.tensor().set_element_type(Type.u8).set_layout(Layout("NHWC"))
        step.model().set_layout(Layout("NCHW"))
        step.preprocess().convert_element_type(Type.f32).custom(
            lambda x: opset13.add(opset13.multiply(x, scale), offset).output(0))
    return steps.build()


def _read(core, path: Path, verified: bool = True):
    """(OpenVINO model, the ONNX metadata_props) of an ONNX file whose tensors' shapes are all known and bounded
    (rtd_edge/model/shapes.py, as onnxruntime's); ``verified``: its content digest was checked before (else it is
    checked here, after OpenVINO has said whether it is ONNX at all and before the metadata, which damage may have
    made undecodable, is read)."""
    completed = complete_model(path)
    try:
        model = core.read_model(completed.source)
    except RuntimeError as err:
        refuse_damaged(path)   # one of ours, damaged, is named so
        raise InputError(f"{path}: not an ONNX model OpenVINO can read ({_openvino_reason(err)})") from None
    if not verified:
        verify_model(path)
    check_shapes(completed, str(path))   # before it is compiled, which folds its constant nodes into new weights
    framework = model.get_rt_info()["framework"] if "framework" in model.get_rt_info() else {}
    return model, {key: str(value.astype(str)) for key, value in framework.items()}


def _chained_interface(path: Path):
    """(metadata, inputs, outputs) of ``path`` where it is an int8 pair graph with its goal-caching graphs
    beside it: OpenVINO then runs those two, chained, in float (its bfloat16 mode cannot compile the int8
    graph). None for any other file."""
    try:
        interface = read_onnx(path).interface
    except (OSError, ValueError):   # no ONNX file: _read says what it is
        return None
    chained = (interface[0].get(contract.PREFIX + "precision") == "int8"
               and all(p.is_file() for p in contract.goal_cache_paths(path)))
    return interface if chained else None


def cannot_run(path: Path, precision: str) -> str | None:
    """Why OpenVINO cannot run the ONNX model ``path`` in ``precision``, None where it can (or where opening it
    will say what is wrong): its bfloat16 mode compiles no int8 graph, unless float goal-caching graphs beside
    it answer its pairs."""
    if precision != "bfloat16" or _chained_interface(path) is not None:
        return None
    try:
        metadata = read_onnx(path).interface[0]
    except (OSError, ValueError):
        return None
    # a bundle's pair graph without its goal-caching graphs: opening it says they are missing, the real fault
    if metadata.get(contract.PREFIX + "precision") != "int8" or SHARED_KEY in metadata:
        return None
    return (f"{path}: OpenVINO's bfloat16 mode cannot run an int8 graph; use --precision float32, or "
            "export the float goal-caching graphs beside it (rtd-edge export --goal-cache)")


def open_model(path: Path, threads: int | None, precision: str = "float32") -> Detector:
    """The pair model on OpenVINO's CPU plugin, and its goal-caching graphs where they lie beside it
    (options as ``runtime.backends.choose`` checked them)."""
    path = check_model_file(path)
    refusal = cannot_run(path, precision)
    if refusal:   # before anything is compiled
        raise InputError(refusal)
    core = shared_core()
    interface = _chained_interface(path)
    chained = interface is not None
    if chained:   # only its contract is read: its weights (made at load from its siblings') would go unused
        verify_model(path)   # before its metadata is trusted
        metadata, inputs, outputs = interface
        check_sources(path, metadata)   # the siblings it was made with, as if it were completed
        info = read_model_info(str(path), metadata, inputs, outputs)
    else:
        model, metadata = _read(core, path, verified=False)
        info = read_model_info(str(path), metadata, _ports(model.inputs), _ports(model.outputs))
    config = {"INFERENCE_PRECISION_HINT": HINTS[precision], "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    goal_name, current_name = info.inputs

    def compile_graph(model, outputs: list[str], graph_path: Path) -> _CompiledGraph:
        try:
            compiled = core.compile_model(_taking_pixels(model, info), "CPU", config)
        except RuntimeError as err:
            reason = _openvino_reason(err)
            raise RuntimeFailure(f"{graph_path}: OpenVINO could not compile the model ({reason})") from None
        return _CompiledGraph(compiled, outputs, str(graph_path))

    goal_cache = open_goal_cache(path, metadata, info.output, lambda sibling: _read(core, sibling), compile_graph,
                                 precision)
    label = precision
    if chained:   # the bundle: the float graphs, chained
        def pair_logits(goal, current):
            maps = goal_cache.goal_lane({goal_name: goal})
            return goal_cache.logits(maps, current_name, current)
    else:
        pair = compile_graph(model, [info.output], path)
        if info.precision == "int8":   # a lone int8 graph: OpenVINO runs its quantized layers in int8
            label = info.precision

        def pair_logits(goal, current):
            return pair({goal_name: goal, current_name: current})[0]
    return Detector(dataclasses.replace(info, precision=label), str(path), pair_logits, goal_cache,
                    backend="openvino")

