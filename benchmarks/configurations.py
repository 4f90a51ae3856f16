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
    default: bool = False       # what --backend auto runs (its pair row and its goal-cached twin)
    requested: str | None = None   # the --precision it was opened with, where the backend takes one

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.detector.info.input_size)


def with_goal_cached(name: str, backend: str, precision: str, detector,
                     requested: str | None = None) -> list[Configuration]:
    """The detector, and the detector with its goal encoded once where it has the goal-caching graphs
    (which may compute in another precision than the pair graph: the bundle's are float)."""
    configs = [Configuration(name, backend, precision, detector, requested=requested)]
    if detector.caches_goals:
        configs.append(Configuration(f"{name}, goal cached", backend, detector.goal_cached_precision, detector,
                                     goal_cached=True, requested=requested))
    return configs


def onnx_configurations(name: str, path: Path, threads: int) -> list[Configuration]:
    from rtd_edge.runtime.detector import Detector

    detector = Detector(path, threads)
    return with_goal_cached(name, "onnxruntime", detector.info.precision, detector)


def mark_auto(configs: list[Configuration]) -> None:
    """Mark the configurations ``--backend auto --precision auto`` runs on this machine."""
    from rtd_edge.detectors import choose_backend

    backend, precision = choose_backend("auto", "auto")
    for config in configs:
        config.default = config.backend == backend and config.requested in (None, precision)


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
        if model is None:   # the bundle holds each backend's graphs: time them as shipped
            model = default_model_path()
            checkpoint = checkpoint or bundled_weights(model)
            configs += onnx_configurations("bundled onnxruntime", model, threads)
            configs += openvino_configurations(model, threads, "bundled ", log)
        elif require_model(model) == CHECKPOINT:
            if not torch_available():
                raise InputError(f"{model}: benchmarking a checkpoint needs the [export] extra (torch, onnx)")
            checkpoint = model
            configs += exported_configurations(checkpoint, Path(scratch), threads, log)
        else:
            configs += onnx_configurations(model.name, model, threads)
            configs += openvino_configurations(model, threads, f"{model.name} ", log)
        mark_auto(configs)
        if checkpoint is not None and torch_available():
            configs.append(torch_configuration(checkpoint, threads))
        yield configs


def openvino_configurations(path: Path, threads: int, prefix: str = "", log=print) -> list[Configuration]:
    """The model on OpenVINO in float32 and bfloat16, where the [openvino] extra is installed."""
    from rtd_edge.openvino_backend import auto_precision, installed, open_openvino

    if not installed():
        return []
    precisions = ("fp32", "bf16")
    if auto_precision() != "bf16":   # emulated bfloat16 is no configuration to run: many times slower
        log("no openvino bf16 rows: this CPU has no native bfloat16 (AMX or AVX512-BF16)")
        precisions = ("fp32",)
    configs = []
    for p in precisions:
        try:
            detector = open_openvino(path, threads, p)
        except InputError as err:   # an int8 graph alone has no bfloat16 path
            log(f"no openvino {p} row: {err}")
            continue
        configs += with_goal_cached(f"{prefix}openvino {p}", "openvino", detector.info.precision, detector, p)
    return configs


def exported_configurations(checkpoint: Path, scratch: Path, threads: int | None, log=print) -> list[Configuration]:
    """The float ONNX graph of ``checkpoint``, exported (and verified) into ``scratch``, on each backend."""
    from rtd_edge.export.onnx_export import export_onnx

    onnx_path = scratch / "float.onnx"
    log(f"exporting the float graphs of {checkpoint} (pair and goal-caching, verified against PyTorch)")
    export_onnx(checkpoint, onnx_path, goal_cache=True)
    return onnx_configurations("onnxruntime fp32", onnx_path, threads) + openvino_configurations(onnx_path, threads,
                                                                                                 log=log)


def bundled_weights(onnx_model: Path) -> Path | None:
    """The PyTorch weights shipped beside the bundled ONNX model, if any."""
    weights = onnx_model.with_suffix(".pt")
    return weights if weights.is_file() else None
