"""What ``rtd-edge bench`` measures: each configuration is a detector plus a label.

A configuration's end-to-end time is ``detector.detect`` on a decoded image pair (preprocess,
inference, decision, regions); its inference time is the backend alone on preprocessed inputs.
"""

from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass
from pathlib import Path

from rtd_edge.detectors import CheckpointBackend, default_model_path
from rtd_edge.errors import InputError
from rtd_edge.model_files import CHECKPOINT, require_model


@dataclass
class Configuration:
    name: str
    backend: str
    precision: str
    detector: object            # a runtime PairDetector
    goal_cached: bool = False   # time detect(goal features, current): the goal encoded beforehand


def with_goal_cached(name: str, backend: str, precision: str, detector) -> list[Configuration]:
    """The detector, and the detector with its goal encoded once where it has the goal-caching graphs."""
    configs = [Configuration(name, backend, precision, detector)]
    if detector.caches_goals:
        configs.append(Configuration(f"{name}, goal cached", backend, precision, detector, goal_cached=True))
    return configs


def onnx_configurations(name: str, path: Path, threads: int) -> list[Configuration]:
    from rtd_edge.runtime.detector import Detector

    detector = Detector(path, threads)
    return with_goal_cached(name, "onnxruntime", detector.info.precision, detector)


def torch_configuration(checkpoint: Path, threads: int) -> Configuration:
    from rtd_edge.runtime.detector import PairDetector
    from rtd_edge.runtime.model_info import REFERENCE

    backend = CheckpointBackend(checkpoint, threads)
    return Configuration("pytorch eager", "torch", "float32", PairDetector(REFERENCE, str(checkpoint), backend))


def torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def configurations(model: Path | None, checkpoint: Path | None, threads: int | None, log=print):
    """The configurations for ``--model`` / ``--checkpoint`` (temporary exports live as long as the block).

    ``log`` gets a line before each long step (an export on the fly takes about a minute).
    """
    with tempfile.TemporaryDirectory(prefix="rtd-bench-") as scratch:
        configs = []
        if model is None:
            model = default_model_path()
            checkpoint = checkpoint or bundled_weights(model)
            configs += onnx_configurations("bundled default", model, threads)
            if checkpoint is not None and torch_available():   # the float graph of the same weights
                configs += exported_configurations(checkpoint, Path(scratch), threads, log)
        elif require_model(model) == CHECKPOINT:
            if not torch_available():
                raise InputError(f"{model}: benchmarking a checkpoint needs the [export] extra (torch, onnx)")
            checkpoint = model
            configs += exported_configurations(checkpoint, Path(scratch), threads, log)
        else:
            configs += onnx_configurations(model.name, model, threads)
        if checkpoint is not None and torch_available():
            configs.append(torch_configuration(checkpoint, threads))
        yield configs


def openvino_configurations(path: Path, threads: int) -> list[Configuration]:
    """The float ONNX graph on OpenVINO in float32 and bfloat16, where the [openvino] extra is installed."""
    try:
        import openvino  # noqa: F401
    except ImportError:
        return []
    from rtd_edge.openvino_backend import open_openvino

    return [config for p in ("fp32", "bf16")
            for config in with_goal_cached(f"openvino {p}", "openvino", "float32" if p == "fp32" else "bfloat16",
                                           open_openvino(path, threads, p))]


def exported_configurations(checkpoint: Path, scratch: Path, threads: int | None, log=print) -> list[Configuration]:
    """The float ONNX graph of ``checkpoint``, exported (and verified) into ``scratch``, on each backend."""
    from rtd_edge.export.onnx_export import export_onnx

    onnx_path = scratch / "float.onnx"
    log(f"exporting the float graphs of {checkpoint} (pair and goal-caching, verified against PyTorch)")
    export_onnx(checkpoint, onnx_path, goal_cache=True)
    return onnx_configurations("onnxruntime fp32", onnx_path, threads) + openvino_configurations(onnx_path, threads)


def bundled_weights(onnx_model: Path) -> Path | None:
    """The PyTorch weights shipped beside the bundled ONNX model, if any."""
    weights = onnx_model.with_suffix(".pt")
    return weights if weights.is_file() else None
