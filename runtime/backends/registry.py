"""The backends by name (``BACKENDS``): each one's module, package, precisions and rank, and whether it is
installed. runtime/backends/__init__.py chooses and opens them; runtime/auto.py measures among them."""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from rtd_edge.model.files import CHECKPOINT, ONNX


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
    # The one backend that imports torch, and only when it opens a checkpoint: the rest of runtime/ is torch-free.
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
