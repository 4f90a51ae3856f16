"""The ONNX Runtime backend: an rtd-edge ONNX model in onnxruntime sessions on the CPU.

``open_session`` is the one way this package opens an onnxruntime session: the runtime, export
verification, int8 calibration and the profiler all use it, so their checks cover what the robot runs.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.capi.onnxruntime_pybind11_state import InvalidArgument, InvalidProtobuf

from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.model.digest import refuse_damaged, verify_model
from rtd_edge.model.files import ONNX, check_model_file, refuse_other_kind
from rtd_edge.runtime.detector import Detector, GoalCache, check_threads, open_goal_cache
from rtd_edge.runtime.images import normalized
from rtd_edge.model.contract import ModelInfo, read_model_info
from rtd_edge.model.shared_weights import complete_model
from rtd_edge.model.shapes import check_shapes


def native_precisions() -> tuple[str, ...]:
    return ("float32",)   # and int8, which is the graph's, not a choice


def open_model(path: Path, threads: int | None, precision: str = "float32") -> Detector:
    """The pair model in one onnxruntime session on the CPU, and its goal-caching graphs where they
    lie beside it. ``threads``: what one inference may use (None: onnxruntime's choice, one per
    physical core); the graph runs its nodes one after another, so it uses no more. The images' pixels
    are normalized in numpy (in the graph they measured no faster here: benchmarks/results.md)."""
    check_threads(threads)
    session = open_session(path, threads)
    verify_model(path)   # before reading metadata that damage may have made undecodable
    name = str(path)
    metadata = session.get_modelmeta().custom_metadata_map
    info = read_model_info(name, metadata, session.get_inputs(), session.get_outputs())
    goal_name, current_name = info.inputs
    run_pair = _runner(session, [info.output], name, info)

    def pair_logits(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
        return run_pair({goal_name: goal, current_name: current})[0]

    def read(sibling: Path):
        sibling_session = open_session(sibling, threads)
        return sibling_session, sibling_session.get_modelmeta().custom_metadata_map

    def compile_graph(sibling_session, outputs: list[str], sibling: Path):
        return _runner(sibling_session, outputs, name, info)

    goal_cache = open_goal_cache(path, metadata, info.output, read, compile_graph)
    return Detector(info, name, pair_logits, goal_cache, backend="onnxruntime")


def session_goal_cache(goal_lane: ort.InferenceSession, detect: ort.InferenceSession) -> GoalCache:
    """Two goal-caching graphs already in sessions (export's verification, the bundle's checks), run as
    the runtime runs them: the goal lane's maps as its graph names them, into the detect graph."""
    features = tuple(o.name for o in goal_lane.get_outputs())
    return GoalCache(_runner(goal_lane, list(features), "the goal lane"),
                     _runner(detect, [o.name for o in detect.get_outputs()], "the detect graph"),
                     identity="", features=features)


def _runner(session: ort.InferenceSession, outputs: list[str], name: str, pixels: ModelInfo | None = None):
    """{input: array} -> the ``outputs``; a failure is one line naming the model ``name``. ``pixels``: the
    contract of the images fed as pixels (Detector.prepare), normalized here for the graph."""
    images = set(pixels.inputs) if pixels else set()

    def run(feeds: dict) -> list[np.ndarray]:
        feeds = {k: normalized(v, pixels) if k in images else v for k, v in feeds.items()}
        try:
            return session.run(outputs, feeds)
        except MemoryError:
            raise
        except Exception as err:  # onnxruntime's own error types carry no common base
            raise RuntimeFailure(f"{name}: inference failed ({_ort_reason(err)})") from None
    return run


def open_session(path: Path, threads: int | None = None, profile_prefix: str | None = None) -> ort.InferenceSession:
    """``path`` in an onnxruntime session on the CPU, nodes one after another on ``threads`` threads
    (None: one per physical core), refused in one line when it is no ONNX model onnxruntime can run, or one whose
    tensors' shapes are not all known and bounded before it runs (rtd_edge/model/shapes.py).
    ``profile_prefix``: write onnxruntime's per-node profile to files named so."""
    if check_model_file(path).stat().st_size == 0:
        raise InputError(f"{path}: not an ONNX model (empty file)")
    refuse_other_kind(path, ONNX, " (export it first: rtd-edge export)")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or 0
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only: the caller reports failures in one line
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    model = complete_model(path)   # its own refusals are already one line naming the file
    try:   # before the session: while onnxruntime opens a graph it folds its constant nodes into new weights
        check_shapes(model, str(path))
    except InputError:
        refuse_damaged(path)   # one of ours, damaged, is named so
        raise
    try:
        return ort.InferenceSession(model.source, sess_options=options, providers=["CPUExecutionProvider"])
    except (InvalidProtobuf, InvalidArgument) as err:
        raise InputError(f"{path}: not an ONNX model ({_ort_reason(err)})") from None
    except MemoryError:
        raise
    except Exception as err:  # a valid protobuf that onnxruntime cannot run (bad graph, unknown op)
        refuse_damaged(path)   # or one of ours, damaged (a weight's name, the shared-weights entry)
        raise InputError(f"{path}: cannot load ONNX model ({_ort_reason(err)})") from None


def _ort_reason(err: Exception) -> str:
    """onnxruntime's first line without its '[ONNXRuntimeError] : 7 : INVALID_PROTOBUF : Load model from X failed:'."""
    return re.sub(r"^\[ONNXRuntimeError\] : \d+ : \w+ : (Load model from .* failed:)?", "", first_line(err))
