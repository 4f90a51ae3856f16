"""What ``rtd-edge bench`` measures: each configuration is a detector plus a label.

A configuration's end-to-end time is ``detector.detect`` on a decoded image pair (preprocess,
inference, decision, regions); its inference time is the backend alone on preprocessed inputs.
"""

from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rtd_edge.errors import InputError
from rtd_edge.model.files import CHECKPOINT, ONNX, bundled_models, bundled_name, require_model
from rtd_edge.runtime import backends


@dataclass
class Configuration:
    name: str
    backend: str
    precision: str              # what it computes in (contract words: float32, bfloat16, int8)
    detector: object            # a runtime Detector
    goal_cached: bool = False   # time detect(goal features, current): the goal encoded beforehand
    default: bool = False       # what --backend auto runs (its pair row and its goal-cached twin)
    requested: str = "float32"  # the --precision it was opened with
    model: str = ""             # the bundled model's name (small, paper), or the model file's name
    auto_reason: str = ""       # on the auto rows: what auto chose and why

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.detector.info.input_size)


def with_goal_cached(prefix: str, detector, requested: str) -> list[Configuration]:
    """The detector, and the detector with its goal encoded once where it has the goal-caching graphs
    (which may compute in another precision than the pair graph: the bundle's are float)."""
    configs = [Configuration(f"{prefix}{detector.runs_on}", detector.backend, detector.info.precision, detector,
                             requested=requested)]
    if detector.caches_goals:
        precision = detector.goal_cached_precision
        configs.append(Configuration(f"{prefix}{detector.backend} {precision}, goal cached", detector.backend,
                                     precision, detector, goal_cached=True, requested=requested))
    return configs


def model_configurations(path: Path, threads: int | None, prefix: str = "", log=print) -> list[Configuration]:
    """The ONNX model on every installed backend, in each precision that backend computes natively here
    (emulated bfloat16 is no configuration to run: many times slower than float32)."""
    configs = []
    for backend in backends.BACKENDS.values():
        if backend.reads != ONNX or not backends.installed(backend.name):
            continue
        native = backend.native_precisions()
        for precision in backend.precisions:
            if precision not in native:
                log(f"no {backend.name} {precision} rows: this CPU does not compute {precision} natively")
                continue
            try:
                detector = backends.open_detector(path, threads, backend.name, precision)
            except InputError as err:   # an int8 graph alone has no bfloat16 path
                log(f"no {backend.name} {precision} row: {err}")
                continue
            configs += with_goal_cached(prefix, detector, precision)
            log(f"opened {prefix}{detector.runs_on}")
    return configs


def mark_auto(configs: list[Configuration], path: Path, threads: int | None) -> None:
    """Mark the configurations ``--backend auto --precision auto`` runs ``path`` on here; its pair row says why,
    in the precision that row computes in (an int8 graph's, not the float32 asked of the backend)."""
    choice = backends.auto_choice(path, threads)
    for config in configs:
        config.default = config.backend == choice.backend and config.requested == choice.precision
        config.auto_reason = choice.reason(config.detector.runs_on) if config.default and not config.goal_cached else ""


def named(model: str, configs: list[Configuration]) -> list[Configuration]:
    for config in configs:
        config.model = model
    return configs


def torch_configuration(checkpoint: Path, threads: int | None, prefix: str = "") -> Configuration:
    detector = backends.open_detector(checkpoint, threads, "torch")
    return Configuration(f"{prefix}pytorch eager", "torch", "float32", detector)


@contextlib.contextmanager
def configurations(model: Path | None, checkpoint: Path | None, threads: int | None, eager: bool = False, log=print,
                   export: Callable[[Path, Path, Callable], Path] | None = None):
    """The configurations for ``--model`` / ``--checkpoint`` (temporary exports live as long as the block), each
    row named by its model (a bundled one by its name, whether it is the only one or one of all), backend and
    precision; ``eager``: with the PyTorch eager row of each model (its checkpoint: ``checkpoint``, a bundled
    model's weight map, or the checkpoint ``model`` is). ``export(checkpoint, folder, log)`` makes a checkpoint's
    float ONNX graphs (rtd_edge.export.onnx_export.export_float, which needs torch: handed in, so that this
    torch-free module imports none of it).

    ``log`` gets a line before each long step (an export on the fly takes about a minute) and one per
    configuration opened.
    """
    with tempfile.TemporaryDirectory(prefix="rtd-bench-") as scratch:
        if model is None or bundled_name(model):   # bundled models, each backend's graphs timed as shipped
            chosen = bundled_models() if model is None else {bundled_name(model): model}
            yield [config for name, path in chosen.items()
                   for config in model_rows(name, path, checkpoint or bundled_weights(path), threads, eager, log)]
            return
        if require_model(model) == CHECKPOINT:
            if export is None or not backends.installed("torch"):
                raise InputError(f"{model}: benchmarking a checkpoint needs the [export] extra (torch, onnx)")
            yield model_rows(model.name, export(model, Path(scratch), log), checkpoint or model, threads, eager, log)
            return
        yield model_rows(model.name, model, checkpoint, threads, eager, log)


def model_rows(name: str, onnx_path: Path, checkpoint: Path | None, threads: int | None, eager: bool,
               log=print) -> list[Configuration]:
    """The ONNX model's configurations, named ``name ...``, auto's marked; with ``eager`` its checkpoint's eager row."""
    configs = model_configurations(onnx_path, threads, f"{name} ", log)
    mark_auto(configs, onnx_path, threads)
    if eager:
        if checkpoint is None:
            raise InputError(f"{name}: --eager needs a PyTorch eager row: give the model's checkpoint (--checkpoint "
                             f"CKPT)")
        if not backends.installed("torch"):
            raise InputError(f"{name}: --eager needs a PyTorch eager row, which needs torch (the [train] extra)")
        configs.append(torch_configuration(checkpoint, threads, f"{name} "))
        log(f"opened {name} pytorch eager")
    return named(name, configs)


def bundled_weights(onnx_model: Path) -> Path | None:
    """The weight map shipped beside the bundled ONNX model (its checkpoint, rebuilt from its graphs), if any."""
    from rtd_edge.model.files import weight_map_path

    weights = weight_map_path(onnx_model)
    return weights if weights.is_file() else None
