"""Opening a detector for any model a user names: ONNX through the runtime, checkpoints through PyTorch.

Both kinds share the runtime's pipeline (``PairDetector``): reading, preprocessing, deciding and
region finding are written once; only the function that turns inputs into logits differs.
"""

from __future__ import annotations

from pathlib import Path

from rtd_edge.errors import InputError, RuntimeFailure, first_line
from rtd_edge.model_files import CHECKPOINT, default_model_path, model_kind


def model_files(model: Path | None) -> list[Path]:
    """The files opening ``model`` reads (None: the bundled one), to keep outputs off them:
    the model, and beside an ONNX model its goal-caching graphs."""
    from rtd_edge.contract import goal_cache_paths

    if model is None:
        try:
            model = default_model_path()
        except InputError:   # open_detector says so, in its turn
            return []
    if not model.is_file() or model_kind(model) == CHECKPOINT:
        return [model]
    return [model, *goal_cache_paths(model)]


BACKENDS = ("auto", "onnxruntime", "openvino")
PRECISIONS = ("auto", "fp32", "bf16")


def add_backend_arguments(parser) -> None:
    """--backend and --precision, for the commands that run a model."""
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="what runs an .onnx model; auto (the default): openvino where the [openvino] extra "
                             "is installed, else onnxruntime (decided by what is installed and the CPU, not by "
                             "timing)")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="with openvino: bf16 uses the CPU's AMX or AVX512-BF16 (not bit-exact); auto (the "
                             "default): bf16 where the CPU has them, else fp32")


def add_threads_argument(parser) -> None:
    """--threads, the same in every command that runs a model."""
    parser.add_argument("--threads", metavar="N", type=int,
                        help="CPU threads for one inference (default: onnxruntime's choice, one per physical core)")


def choose_backend(backend: str, precision: str) -> tuple[str, str]:
    """What ``auto`` means on this machine for an ONNX model: OpenVINO where it is installed (it
    measured faster than ONNX Runtime on both the float and the int8 graph), bfloat16 where the CPU
    computes it natively; else ONNX Runtime. Decided by what is installed and by CPU features,
    never by timing at start-up."""
    from rtd_edge import openvino_backend

    if backend not in BACKENDS or precision not in PRECISIONS:
        raise InputError(f"--backend {backend!r} --precision {precision!r}: choose from {', '.join(BACKENDS)} "
                         f"and {', '.join(PRECISIONS)}")
    if backend == "auto":
        backend = "openvino" if openvino_backend.installed() else "onnxruntime"
    if precision == "auto":
        precision = openvino_backend.auto_precision() if backend == "openvino" else "fp32"
    return backend, precision


def open_detector(model: Path | None = None, threads: int | None = None, backend: str = "auto",
                  precision: str = "auto"):
    """A detector for ``model`` (ONNX via the runtime, a checkpoint via PyTorch, told by its bytes); None: the
    bundled model. ``backend`` and ``precision`` as the CLI's --backend and --precision."""
    from rtd_edge.model_files import require_model
    from rtd_edge.runtime.detector import Detector, PairDetector, check_threads
    from rtd_edge.runtime.model_info import REFERENCE

    check_threads(threads)
    kind = require_model(model) if model is not None else None
    if kind == CHECKPOINT:
        if backend == "openvino":
            raise InputError(f"{model}: --backend openvino runs .onnx models; export the checkpoint first")
        if precision not in ("auto", "fp32"):
            raise InputError(f"--precision {precision} needs --backend openvino and an .onnx model")
        # A checkpoint carries no metadata: it is the reference network, with the reference's contract.
        return PairDetector(REFERENCE, str(model), CheckpointBackend(model, threads), backend="torch")
    backend, precision = choose_backend(backend, precision)
    if backend == "onnxruntime" and precision == "bf16":
        raise InputError("--precision bf16 needs --backend openvino (pip install 'rtd-edge[openvino]')")
    if backend == "openvino":
        from rtd_edge.openvino_backend import open_openvino

        return open_openvino(model or default_model_path(), threads, precision)
    return Detector(model, threads)


class CheckpointBackend:
    """Logits from a PyTorch checkpoint, for the runtime's shared pipeline (needs the [train] extra)."""

    def __init__(self, path: Path, threads: int | None = None):
        from rtd_edge.runtime.detector import check_threads

        check_threads(threads)
        try:
            import torch
        except ImportError:
            raise InputError(
                f"{path}: a PyTorch checkpoint needs the [train] extra (pip install 'rtd-edge[train]'); "
                "or export it to ONNX first (rtd-edge export) and pass the .onnx file"
            ) from None
        from rtd_edge.checkpoint import load_model

        if threads:
            torch.set_num_threads(threads)
        self.name = str(path)
        self._torch = torch
        self.model = load_model(path)

    def __call__(self, goal, current):
        torch = self._torch
        # The checkpoint's forward takes goal then current stacked as 6 channels.
        x = torch.cat([torch.from_numpy(goal), torch.from_numpy(current)], dim=1)
        try:
            with torch.inference_mode():
                return self.model(x).float().numpy()
        except RuntimeError as err:
            raise RuntimeFailure(f"{self.name}: inference failed ({first_line(err)})") from None
