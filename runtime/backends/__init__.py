"""The backends, by name: what runs a model, each opened the same way into the runtime's pipeline.

Each backend is one module with two functions, and a third where some graph it reads cannot run in one
of its precisions:

    open_model(path, threads, precision) -> Detector         # the pipeline of runtime/detector.py
    native_precisions() -> tuple[str, ...]                  # what this CPU computes natively, fastest first
    cannot_run(path, precision) -> str | None               # why not, read from the file (auto skips those)

``open_detector`` (the Python API), the CLI's ``--backend``/``--precision`` and ``rtd-edge bench``
all read ``BACKENDS`` (registry.py); options are checked here, once, before a backend opens anything.
Adding a backend is one module and one line in registry.py.
"""

from __future__ import annotations

from pathlib import Path

from rtd_edge.errors import InputError
from rtd_edge.model.files import CHECKPOINT, ONNX, default_model_path, model_path, require_model, weight_map_path
from rtd_edge.model.protobuf import files_read_once
from rtd_edge.runtime.backends import registry
from rtd_edge.runtime.backends.registry import BACKENDS, CHOICES, PRECISION_CHOICES, Backend, installed

__all__ = ["BACKENDS", "CHOICES", "PRECISION_CHOICES", "Backend", "add_arguments", "add_threads_argument", "choose",
           "installed", "open_detector"]


def choose(backend: str = "auto", precision: str = "auto", kind: str = ONNX,
           model: str = "the model", path: Path | None = None) -> tuple[Backend, str]:
    """The backend and the precision that ``backend`` and ``precision`` (possibly ``auto``) mean for a
    model of ``kind`` on this machine, checked.

    ``auto`` here is the fixed rule: the installed backend of the lowest ``rank`` among those that read
    the model's kind (a checkpoint: torch; an ONNX model: OpenVINO, else ONNX Runtime), in the precision
    it computes fastest on this CPU
    (bfloat16 only where it is native: emulated, it is slower than float32). ``open_detector``
    measures instead where a model file is at hand (runtime/auto.py). With the model's ``path``, an ``auto``
    precision is the fastest one that can run it (not OpenVINO's bfloat16 for an int8 graph alone).
    """
    if backend not in CHOICES:
        raise InputError(f"--backend {backend!r}: choose from {', '.join(CHOICES)}")
    if precision not in PRECISION_CHOICES:
        raise InputError(f"--precision {precision!r}: choose from {', '.join(PRECISION_CHOICES)}")
    if backend == "auto":
        readers = sorted((b for b in BACKENDS.values() if b.reads == kind), key=lambda b: b.rank)
        # none installed: the first, which then says what to install
        backend = next((b.name for b in readers if registry.installed(b.name)), readers[0].name)
    chosen = BACKENDS[backend]
    if chosen.reads != kind:
        hint = "; export the checkpoint first (rtd-edge export)" if kind == CHECKPOINT else ""
        raise InputError(f"{model}: --backend {backend} cannot run {kind} ({chosen.reads} only){hint}")
    if not registry.installed(backend):
        raise InputError(chosen.missing.format(model=model))
    if precision == "auto":
        native = chosen.native_precisions()
        precision = next((p for p in native if path is None or chosen.cannot_run(path, p) is None), native[0])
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
    with files_read_once():   # each step below reads the model's files: its kind, auto's cache, the backend's checks
        path = model_path(model) if model is not None else default_model_path()
        kind = require_model(path) if model is not None else ONNX
        reads_checkpoints = backend in BACKENDS and BACKENDS[backend].reads == CHECKPOINT
        if reads_checkpoints and kind == ONNX and weight_map_path(path).is_file():
            path, kind = weight_map_path(path), CHECKPOINT   # a bundle: the checkpoint its weight map rebuilds
        if backend == "auto" and precision == "auto" and kind == ONNX:
            choice = auto_choice(path, threads)
            backend, precision = choice.backend, choice.precision
        chosen, precision = choose(backend, precision, kind, str(path), path)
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

