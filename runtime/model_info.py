"""The input/output contract of a model, read from its ONNX metadata (see ``rtd_edge.contract``).

The runtime assumes nothing about a model that its metadata does not say: a future export
with another input size, normalization or class order runs unchanged, and a file that does
not carry the contract is refused with one line naming it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Mapping, Sequence

from rtd_edge import contract
from rtd_edge.errors import InputError

REQUIRED_KEYS = ("format", "inputs", "output", "input_size", "color_order", "normalization", "changed_class")
COLOR_ORDERS = ("BGR", "RGB")
# Scale and offset beyond this are no normalization of 8-bit pixels; they would overflow float32.
MAX_NORMALIZATION = 1e6


@dataclass(frozen=True)
class ModelInfo:
    """What a caller must know to feed the model and read its output."""

    inputs: tuple[str, str]  # graph input names, goal first
    output: str
    input_size: tuple[int, int]  # (height, width)
    color_order: str
    scale: float
    offset: float
    changed_class: int
    precision: str = "float32"


# The reference network's contract, for a checkpoint that carries no metadata of its own.
REFERENCE = ModelInfo(
    inputs=contract.INPUT_NAMES,
    output=contract.OUTPUT_NAME,
    input_size=contract.INPUT_SIZE,
    color_order=contract.COLOR_ORDER,
    scale=contract.SCALE,
    offset=contract.OFFSET,
    changed_class=contract.CHANGED_CLASS,
)


def read_model_info(
    model_name: str,
    metadata: Mapping[str, str],
    graph_inputs: Sequence,
    graph_outputs: Sequence,
) -> ModelInfo:
    """Parse the contract from ``metadata`` and check it against the graph's own inputs and outputs.

    ``graph_inputs`` and ``graph_outputs`` are onnxruntime's NodeArgs (``name``, ``shape`` with
    symbolic dimensions as strings or None, ``type``).
    """

    def fail(problem: str) -> InputError:
        return InputError(f"{model_name}: {problem}")

    missing = [contract.PREFIX + key for key in REQUIRED_KEYS if contract.PREFIX + key not in metadata]
    if missing:
        raise fail(f"not an rtd-edge model: metadata lacks {', '.join(missing)} (export it with rtd-edge export)")

    def value(key: str) -> str:
        text = metadata[contract.PREFIX + key]
        if len(text) > contract.MAX_VALUE_CHARS:
            raise fail(f"metadata {contract.PREFIX}{key} is longer than {contract.MAX_VALUE_CHARS} characters")
        return text

    def json_value(key: str):
        try:
            return json.loads(value(key))
        except (json.JSONDecodeError, RecursionError):  # RecursionError: nested deeper than Python's stack
            raise fail(f"metadata {contract.PREFIX}{key} is not JSON: {value(key)[:80]!r}") from None

    if value("format") != contract.FORMAT_VERSION:
        raise fail(f"contract format {value('format')!r} is not supported "
                   f"(this runtime reads {contract.FORMAT_VERSION!r})")

    inputs = json_value("inputs")
    if not (isinstance(inputs, list) and len(inputs) == 2 and all(isinstance(n, str) for n in inputs)):
        raise fail(f"metadata {contract.PREFIX}inputs must list two input names, got {value('inputs')[:80]!r}")
    size = json_value("input_size")
    if not (isinstance(size, list) and len(size) == 2 and all(_is_int(n, 1, contract.MAX_INPUT_SIDE) for n in size)):
        raise fail(f"metadata {contract.PREFIX}input_size must be [height, width] of 1 to {contract.MAX_INPUT_SIDE} "
                   f"pixels, got {value('input_size')[:80]!r}")
    norm = json_value("normalization")
    if not (isinstance(norm, dict) and all(_is_number(norm.get(k)) for k in ("scale", "offset"))):
        raise fail(f"metadata {contract.PREFIX}normalization must hold numbers scale and offset "
                   f"(finite, at most {MAX_NORMALIZATION:g} in size), got {value('normalization')[:80]!r}")
    color_order = value("color_order")
    if color_order not in COLOR_ORDERS:
        raise fail(f"colour order {color_order!r} is not supported (expected one of {', '.join(COLOR_ORDERS)})")
    if value("changed_class") not in ("0", "1"):
        raise fail(f"metadata {contract.PREFIX}changed_class must be 0 or 1, got {value('changed_class')!r}")

    info = ModelInfo(
        inputs=(inputs[0], inputs[1]),
        output=value("output"),
        input_size=(size[0], size[1]),
        color_order=color_order,
        scale=float(norm["scale"]),
        offset=float(norm["offset"]),
        changed_class=int(value("changed_class")),
        precision=value("precision") if contract.PREFIX + "precision" in metadata else "float32",
    )
    _check_graph(info, graph_inputs, graph_outputs, fail)
    return info


def _is_int(n, low: int, high: int) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and low <= n <= high


def _is_number(x) -> bool:
    """Not bool; ``abs(x) <= limit`` is false for NaN and infinities, and exact for huge JSON integers."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) <= MAX_NORMALIZATION


def _check_graph(info: ModelInfo, graph_inputs, graph_outputs, fail) -> None:
    """The metadata must describe this graph: same names, float inputs of [1, 3, H, W], 2-class output."""
    by_name = {spec.name: spec for spec in graph_inputs}
    if sorted(by_name) != sorted(info.inputs):
        raise fail(f"graph inputs {sorted(by_name)} do not match the metadata's {list(info.inputs)}")
    for name in info.inputs:
        spec = by_name[name]
        if spec.type != "tensor(float)":
            raise fail(f"input {name!r} is {spec.type}, expected tensor(float)")
        if not _shape_fits(spec.shape, (1, 3, *info.input_size)):
            height, width = info.input_size
            raise fail(f"input {name!r} has shape {list(spec.shape)}, expected [1, 3, {height}, {width}]")
    outputs = {spec.name: spec for spec in graph_outputs}
    if info.output not in outputs:
        raise fail(f"graph has no output {info.output!r} (it has {sorted(outputs)})")
    shape = outputs[info.output].shape
    if len(shape) != 4 or not _shape_fits(shape[1:2], (2,)):
        raise fail(f"output {info.output!r} has shape {list(shape)}, expected [1, 2, H, W] logits")


def _shape_fits(shape: Sequence[int | str | None], expected: Sequence[int]) -> bool:
    """Symbolic dimensions (strings or None) fit any size; fixed ones must be equal."""
    return len(shape) == len(expected) and all(not isinstance(d, int) or d == e for d, e in zip(shape, expected))


def read_model_file(path) -> ModelInfo:
    """The contract of the ONNX model at ``path``, checked against its graph, without opening a session
    (for those that only describe or convert a model); its content digest is checked first."""
    from rtd_edge.model_digest import verify_model
    from rtd_edge.model_files import onnx_interface

    verify_model(path)
    try:
        metadata, inputs, outputs = onnx_interface(path)
    except ValueError:
        raise InputError(f"{path}: not an ONNX model (its bytes do not parse as one)") from None
    return read_model_info(str(path), metadata, inputs, outputs)
