"""The ONNX Runtime backend: an rtd-edge ONNX model in onnxruntime sessions on the CPU.

``open_session`` is the one way this package opens an onnxruntime session: the runtime, export
verification, int8 calibration and the profiler all use it, so their checks cover what the robot runs.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.capi.onnxruntime_pybind11_state import InvalidArgument, InvalidProtobuf

from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.model_digest import verify_model
from rtd_edge.model_files import ONNX, check_model_file, default_model_path, refuse_other_kind
from rtd_edge.model_files import model_path as resolve_model   # Detector's argument is called model_path
from rtd_edge.runtime.detector import PairDetector, check_threads, open_goal_cache
from rtd_edge.runtime.model_info import read_model_info


def native_precisions() -> tuple[str, ...]:
    return ("float32",)   # and int8, which is the graph's, not a choice


def open_model(path: Path, threads: int | None, precision: str = "float32") -> PairDetector:
    return Detector(path, threads)


class Detector(PairDetector):
    """An rtd-edge ONNX model in one onnxruntime session on the CPU.

    ``model_path`` is a path or a bundled model's name (default: the default bundled model).
    ``threads`` sets the threads one inference may use (default: onnxruntime's choice, one per
    physical core); the graph runs its nodes
    one after another, so it uses no more. With the goal-caching graphs beside the model
    (``--goal-cache``, and in the bundle), ``encode_goal`` works.
    """

    def __init__(self, model_path: str | os.PathLike | None = None, threads: int | None = None):
        check_threads(threads)
        self.model_path = resolve_model(model_path) if model_path is not None else default_model_path()
        self.session = open_session(self.model_path, threads)
        verify_model(self.model_path)   # before reading metadata that damage may have made undecodable
        name = str(self.model_path)
        metadata = self.session.get_modelmeta().custom_metadata_map
        info = read_model_info(name, metadata, self.session.get_inputs(), self.session.get_outputs())
        goal_name, current_name = info.inputs
        self.name = name  # before super().__init__: _run's errors name the model

        def pair_logits(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
            return self._run(self.session, [info.output], {goal_name: goal, current_name: current})[0]

        def read(sibling: Path):
            session = open_session(sibling, threads)
            return session, session.get_modelmeta().custom_metadata_map

        def compile_graph(session, outputs: list[str], sibling: Path):
            return lambda feeds: self._run(session, outputs, feeds)

        goal_cache = open_goal_cache(self.model_path, metadata, info.output, read, compile_graph)
        super().__init__(info, name, pair_logits, goal_cache, backend="onnxruntime")

    def close(self) -> None:
        super().close()
        self.session = None

    def _run(self, session: ort.InferenceSession, outputs: list[str], feeds: dict) -> list[np.ndarray]:
        try:
            return session.run(outputs, feeds)
        except MemoryError:
            raise
        except Exception as err:  # onnxruntime's own error types carry no common base
            raise RuntimeFailure(f"{self.name}: inference failed ({_ort_reason(err)})") from None


def open_session(path: Path, threads: int | None = None, profile_prefix: str | None = None) -> ort.InferenceSession:
    """``path`` in an onnxruntime session on the CPU, nodes one after another on ``threads`` threads
    (None: one per physical core), refused in one line when it is no ONNX model onnxruntime can run.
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
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except (InvalidProtobuf, InvalidArgument) as err:
        raise InputError(f"{path}: not an ONNX model ({_ort_reason(err)})") from None
    except MemoryError:
        raise
    except Exception as err:  # a valid protobuf that onnxruntime cannot run (bad graph, unknown op)
        raise InputError(f"{path}: cannot load ONNX model ({_ort_reason(err)})") from None


def _ort_reason(err: Exception) -> str:
    """onnxruntime's first line without its '[ONNXRuntimeError] : 7 : INVALID_PROTOBUF : Load model from X failed:'."""
    return re.sub(r"^\[ONNXRuntimeError\] : \d+ : \w+ : (Load model from .* failed:)?", "", first_line(err))
