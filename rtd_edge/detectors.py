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


BACKENDS = ("onnxruntime", "openvino")


def add_backend_arguments(parser) -> None:
    """--backend and --precision, for the commands that run a model."""
    parser.add_argument("--backend", choices=BACKENDS, default="onnxruntime",
                        help="what runs an .onnx model (openvino needs the [openvino] extra)")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                        help="with --backend openvino: bf16 uses the CPU's AMX (not bit-exact)")


def add_threads_argument(parser) -> None:
    """--threads, the same in every command that runs a model."""
    parser.add_argument("--threads", metavar="N", type=int,
                        help="CPU threads for one inference (default: onnxruntime's choice, one per physical core)")


def open_detector(model: Path | None, threads: int | None, backend: str = "onnxruntime",
                  precision: str = "fp32"):
    """A detector for ``model`` (ONNX via the runtime, a checkpoint via PyTorch, told by its bytes); None: the bundled model."""
    from rtd_edge.model_files import require_model
    from rtd_edge.runtime.detector import Detector, PairDetector, check_threads
    from rtd_edge.runtime.model_info import REFERENCE

    check_threads(threads)
    kind = require_model(model) if model is not None else None
    if backend == "openvino":
        if kind == CHECKPOINT:
            raise InputError(f"{model}: --backend openvino runs .onnx models; export the checkpoint first")
        from rtd_edge.openvino_backend import open_openvino

        return open_openvino(model or default_model_path(), threads, precision)
    if precision != "fp32":
        raise InputError(f"--precision {precision} needs --backend openvino")
    if kind == CHECKPOINT:
        # A checkpoint carries no metadata: it is the reference network, with the reference's contract.
        return PairDetector(REFERENCE, str(model), CheckpointBackend(model, threads))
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
