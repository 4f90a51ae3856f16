"""The backends, by name: what runs a model, each opened the same way into the runtime's pipeline.

Each backend is one module with two functions, and a third where some graph it reads cannot run in one
of its precisions:

    open_model(path, threads, precision) -> Detector         # the pipeline of runtime/detector.py
    native_precisions() -> tuple[str, ...]                  # what this CPU computes natively, fastest first
    cannot_run(path, precision) -> str | None               # why not, read from the file (auto skips those)

``open_detector`` (the Python API), the CLI's ``--backend``/``--precision`` and ``rtd-edge bench``
all read ``BACKENDS``; options are checked here, once, before a backend opens anything. Adding a
backend is one module and one line below.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from rtd_edge.errors import InputError
from rtd_edge.model.files import CHECKPOINT, ONNX, default_model_path, model_path, require_model, weight_map_path


@dataclass(frozen=True)
class Backend:
    name: str                     # what --backend calls it
    module: str                   # the module with open_model and native_precisions, imported on first use
    library: str                  # the package it needs
    missing: str                  # the line to say where that package is not installed ({model}: the model)
    reads: str                    # the kind of model file it opens (model_files.ONNX or CHECKPOINT)
    precisions: tuple[str, ...]   # what --precision may ask of it, in the contract's words (float32, bfloat16)
    rank: int                     # the fixed auto rule's preference among installed backends of one kind: lowest
    # Set before its package is first imported (OpenVINO's import sends a telemetry event unless opted out).
    environment: dict[str, str] = field(default_factory=dict)

    def import_library(self):
        """The backend's package, imported with its environment set first (nothing leaves the machine)."""
        os.environ.update(self.environment)
        return importlib.import_module(self.library)

    def native_precisions(self) -> tuple[str, ...]:
        return importlib.import_module(self.module).native_precisions()

    def cannot_run(self, path: Path, precision: str) -> str | None:
        """Why this backend cannot run the model ``path`` in ``precision`` (None: it can, as far as the file says)."""
        check = getattr(importlib.import_module(self.module), "cannot_run", None)
        return check(path, precision) if check else None

    def open(self, path: Path, threads: int | None, precision: str):
        return importlib.import_module(self.module).open_model(path, threads, precision)


BACKENDS = {backend.name: backend for backend in (
    # ONNX Runtime runs a graph in the precision it was exported in (float32, or int8 after quantization).
    Backend("onnxruntime", "rtd_edge.runtime.backends.onnxruntime", "onnxruntime",
            "--backend onnxruntime needs onnxruntime (pip install rtd-edge)", ONNX, ("float32",), rank=2),
    Backend("openvino", "rtd_edge.runtime.backends.openvino", "openvino",
            "--backend openvino needs the [openvino] extra (pip install 'rtd-edge[openvino]')", ONNX,
            ("float32", "bfloat16"), rank=1, environment={"OPENVINO_TELEMETRY_OPTOUT": "1"}),
    # Torch code lives in rtd_edge/, outside the torch-free runtime.
    Backend("torch", "rtd_edge.runtime.backends.torch", "torch",
            "{model}: a PyTorch checkpoint needs the [train] extra (pip install 'rtd-edge[train]'); or export it "
            "to ONNX first (rtd-edge export) and pass the .onnx file", CHECKPOINT, ("float32",), rank=1),
)}
CHOICES = ("auto", *BACKENDS)                      # --backend
PRECISION_CHOICES = ("auto", *dict.fromkeys(p for b in BACKENDS.values() for p in b.precisions))   # --precision


def installed(name: str) -> bool:
    """Whether the backend's package imports (imported, not looked up: a broken install is not one)."""
    try:
        BACKENDS[name].import_library()
    except ImportError:
        return False
    return True


def choose(backend: str = "auto", precision: str = "auto", kind: str = ONNX,
           model: str = "the model") -> tuple[Backend, str]:
    """The backend and the precision that ``backend`` and ``precision`` (possibly ``auto``) mean for a
    model of ``kind`` on this machine, checked.

    ``auto`` here is the fixed rule: the installed backend of the lowest ``rank`` among those that read
    the model's kind (a checkpoint: torch; an ONNX model: OpenVINO, else ONNX Runtime), in the precision
    it computes fastest on this CPU
    (bfloat16 only where it is native: emulated, it is slower than float32). ``open_detector``
    measures instead where a model file is at hand (runtime/auto.py).
    """
    if backend not in CHOICES:
        raise InputError(f"--backend {backend!r}: choose from {', '.join(CHOICES)}")
    if precision not in PRECISION_CHOICES:
        raise InputError(f"--precision {precision!r}: choose from {', '.join(PRECISION_CHOICES)}")
    if backend == "auto":
        readers = sorted((b for b in BACKENDS.values() if b.reads == kind), key=lambda b: b.rank)
        backend = next((b.name for b in readers if installed(b.name)), readers[0].name)   # none: say what to install
    chosen = BACKENDS[backend]
    if chosen.reads != kind:
        hint = "; export the checkpoint first (rtd-edge export)" if kind == CHECKPOINT else ""
        raise InputError(f"{model}: --backend {backend} cannot run {kind} ({chosen.reads} only){hint}")
    if not installed(backend):
        raise InputError(chosen.missing.format(model=model))
    if precision == "auto":
        precision = chosen.native_precisions()[0]
    if precision not in chosen.precisions:
        others = [name for name, b in BACKENDS.items() if precision in b.precisions and b.reads == kind]
        need = f"--backend {' or '.join(others)}" if others else "an exported .onnx model (rtd-edge export)"
        raise InputError(f"--precision {precision} needs {need}; {backend} computes in {', '.join(chosen.precisions)}")
    return chosen, precision


def open_detector(model: str | Path | None = None, threads: int | None = None, backend: str = "auto",
                  precision: str = "auto"):
    """A detector for ``model`` (a bundled model's name, ``small`` or ``paper``; None: the default one;
    else a path to an ONNX model or a checkpoint, told by its bytes), on ``backend`` in ``precision``,
    as the CLI's --backend and --precision."""
    from rtd_edge.runtime.detector import check_threads

    check_threads(threads)
    path = model_path(model) if model is not None else default_model_path()
    kind = require_model(path) if model is not None else ONNX
    reads_checkpoints = backend in BACKENDS and BACKENDS[backend].reads == CHECKPOINT
    if reads_checkpoints and kind == ONNX and weight_map_path(path).is_file():
        path, kind = weight_map_path(path), CHECKPOINT   # a bundle: the checkpoint its weight map rebuilds
    if backend == "auto" and precision == "auto" and kind == ONNX:
        choice = auto_choice(path, threads)
        backend, precision = choice.backend, choice.precision
    chosen, precision = choose(backend, precision, kind, str(path))
    return chosen.open(path, threads, precision)


def auto_choice(path: Path, threads: int | None):
    """What --backend auto runs the ONNX model ``path`` on, measured once per CPU and model (runtime/auto.py)."""
    from rtd_edge.runtime.auto import auto_choice as measured

    return measured(path, threads)


def add_arguments(parser) -> None:
    """--threads, --backend and --precision, the same in every command that runs a model."""
    add_threads_argument(parser)
    parser.add_argument("--backend", choices=CHOICES, default="auto",
                        help="what runs the model; auto (the default): a checkpoint on torch, an .onnx model on "
                             "the backend and precision measured fastest for it on this CPU (once; cached, see "
                             "README: Backends)")
    parser.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                        help="what a float graph computes in: bfloat16 (openvino only) uses the CPU's AMX or "
                             "AVX512-BF16 and is not bit-exact; auto (the default): bfloat16 where the CPU has "
                             "them natively, else float32. An int8 graph computes in int8")


def add_threads_argument(parser) -> None:
    parser.add_argument("--threads", metavar="N", type=int,
                        help="CPU threads for one inference (default: the backend's choice, one per physical core)")

