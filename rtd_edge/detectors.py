"""Opening a detector for any model a user names: ONNX through the runtime, checkpoints through PyTorch.

Both kinds share the runtime's pipeline (``PairDetector``): reading, preprocessing, deciding and
region finding are written once; only the function that turns inputs into logits differs.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from rtd_edge.errors import InputError, RuntimeFailure, first_line

DEFAULT_MODEL = "models/default.onnx"  # inside the rtd_edge package
CHECKPOINT_SUFFIXES = (".pt", ".pth")


def default_model_path() -> Path:
    resource = resources.files("rtd_edge").joinpath(*DEFAULT_MODEL.split("/"))
    if not resource.is_file():
        raise InputError("no default model is bundled yet; pass --model MODEL.onnx")
    return Path(str(resource))


BACKENDS = ("onnxruntime", "openvino")


def add_backend_arguments(parser) -> None:
    """--backend and --precision, for the commands that run a model."""
    parser.add_argument("--backend", choices=BACKENDS, default="onnxruntime",
                        help="what runs an .onnx model (openvino needs the [openvino] extra)")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                        help="with --backend openvino: bf16 uses the CPU's AMX (not bit-exact)")


def open_detector(model: Path | None, threads: int | None, backend: str = "onnxruntime",
                  precision: str = "fp32"):
    """A detector for ``model``: ONNX via the runtime, .pt/.pth via PyTorch, None: the bundled model."""
    from rtd_edge.runtime.detector import Detector, PairDetector, check_model_file
    from rtd_edge.runtime.model_info import REFERENCE

    if backend == "openvino":
        if model is not None and model.suffix.lower() in CHECKPOINT_SUFFIXES:
            raise InputError(f"{model}: --backend openvino runs .onnx models; export the checkpoint first")
        from rtd_edge.openvino_backend import open_openvino

        return open_openvino(model or default_model_path(), threads, precision)
    if precision != "fp32":
        raise InputError(f"--precision {precision} needs --backend openvino")
    if model is None:
        return Detector(default_model_path(), threads)
    if model.suffix.lower() in CHECKPOINT_SUFFIXES:
        check_model_file(model)
        # A checkpoint carries no metadata: it is the reference network, with the reference's contract.
        return PairDetector(REFERENCE, str(model), CheckpointBackend(model, threads))
    return Detector(model, threads)


class CheckpointBackend:
    """Logits from a PyTorch checkpoint, for the runtime's shared pipeline (needs the [train] extra)."""

    def __init__(self, path: Path, threads: int | None = None):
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
