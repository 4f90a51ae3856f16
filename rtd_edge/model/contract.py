"""The input/output contract of an rtd-edge ONNX model, as recorded in its ``metadata_props``: the keys the
exporter writes (``metadata_props``) and their reader (``read_model_info``, ``ModelInfo``).

The exporter writes these keys; the runtime reads them and assumes nothing else. Values are
strings (ONNX metadata is string-to-string); structured values are JSON.

| key                       | example value                          | meaning                                   |
|---------------------------|----------------------------------------|-------------------------------------------|
| rtd_edge.format           | "1"                                    | version of this contract                  |
| rtd_edge.inputs           | '["goal", "current"]'                  | graph input names, goal lane first        |
| rtd_edge.output           | "logits"                               | graph output name, [1, 2, H, W] logits    |
| rtd_edge.input_size       | "[256, 256]"                           | [height, width] the graph expects         |
| rtd_edge.color_order      | "BGR"                                  | channel order of the 3-channel inputs     |
| rtd_edge.normalization    | '{"scale": 0.0078125, "offset": -1.0}' | x = uint8 * scale + offset, per channel   |
| rtd_edge.changed_class    | "1"                                    | class index of "rearrangement target"     |
| rtd_edge.config           | JSON of RTDConfig                      | the network's hyperparameters             |
| rtd_edge.source_sha256    | hex digest                             | SHA-256 of the checkpoint it came from    |
| rtd_edge.precision        | "float32" or "int8"                    | what the graph computes in                |
| rtd_edge.content_sha256   | hex digest                             | SHA-256 of the file's other bytes (last)  |

The runtime assumes nothing about a model that its metadata does not say: a future export
with another input size, normalization or class order runs unchanged, and a file that does
not carry the contract is refused with one line naming it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Mapping, Sequence

from rtd_edge.errors import InputError, is_whole_number

PREFIX = "rtd_edge."
FORMAT_VERSION = "1"
# Written last into every ONNX file rtd-edge writes, checked by every backend (rtd_edge/model/digest.py).
DIGEST_KEY = PREFIX + "content_sha256"

# The reference's contract (docs/parity-fixture.md): cv2.imread BGR uint8, x / 128 - 1.
INPUT_SIZE = (256, 256)
COLOR_ORDER = "BGR"
SCALE = 1.0 / 128.0
OFFSET = -1.0
CHANGED_CLASS = 1
INPUT_NAMES = ("goal", "current")
OUTPUT_NAME = "logits"

# Bounds on what a model file may declare (its metadata here, a checkpoint's config likewise):
# a side bounds the memory one pair takes to prepare and run, a length bounds a value read.
MAX_INPUT_SIDE = 1024

# torch's ONNX exporter implements opset 18 and newer; an older request would silently come out as 18.
MIN_OPSET = 18
# Opset 20 has a Gelu operator: one node where 18 needs Div, Erf, Add and two Muls.
DEFAULT_OPSET = 20
MAX_VALUE_CHARS = 4096

KEYS = (
    "format", "inputs", "output", "input_size", "color_order",
    "normalization", "changed_class", "config", "source_sha256", "precision",
)


def normalize_pixels(pixels, scale: float, offset: float):
    """uint8 pixels (any shape) -> float32 ``pixels * scale + offset``: the model's input values.

    The runtime, the exporter's verification and the training data all normalize through this one
    function, so the graph sees in use the values it was trained and verified on.
    """
    import numpy as np  # here, not above: the CLI's parser imports this module and stays numpy-free

    # float32 arithmetic throughout, so scale 1/128 and offset -1 equal the reference's x / 128 - 1 bit for bit;
    # one array written, not three (the cast, the product and the sum each made one).
    out = np.multiply(pixels, np.float32(scale), dtype=np.float32)
    out += np.float32(offset)
    return out


def reference_pair():
    """Paths of the authors' fixture pair (goal.png, current.png) shipped in the package."""
    from importlib import resources

    folder = resources.files("rtd_edge").joinpath("reference")
    return folder.joinpath("goal.png"), folder.joinpath("current.png")


# Goal caching: the goal lane and the rest of the network as two graphs beside the pair model
# (metadata rtd_edge.role "goal_lane" and "detect_from_goal"), joined by the goal lane's maps:
# h1..h4, and the detail map where the network has a detail path.
GOAL_FEATURES = ("goal_h1", "goal_h2", "goal_h3", "goal_h4")
GOAL_DETAIL = "goal_detail"
CSCDNET_GOAL_FEATURES = tuple(f"goal_f{i}" for i in range(1, 7))   # CSCDNet's lane: f1..f6


def goal_features(config: dict) -> tuple[str, ...]:
    """The goal lane's maps, in order, for a network's config (the checkpoint's, or the metadata's)."""
    if config.get("architecture") == "cscdnet":
        return CSCDNET_GOAL_FEATURES
    return GOAL_FEATURES + ((GOAL_DETAIL,) if config.get("detail_dim") else ())


# The goal-caching graphs by role, in goal_cache_paths' order: how weight maps and shared weights name them.
GOAL_CACHE_ROLES = ("goal", "detect")


def goal_cache_paths(model_path):
    """(goal-lane graph, detect-from-goal graph) beside an exported pair model."""
    from pathlib import Path

    model_path = Path(model_path)
    return model_path.with_suffix(".goal.onnx"), model_path.with_suffix(".detect.onnx")


def metadata_props(input_size, config_json: str, source_sha256: str, precision: str = "float32",
                   changed_class: int = CHANGED_CLASS) -> dict[str, str]:
    """The metadata_props of an exported model: this module's contract, as ONNX's strings."""
    import json

    values = {
        "format": FORMAT_VERSION,
        "inputs": json.dumps(list(INPUT_NAMES)),
        "output": OUTPUT_NAME,
        "input_size": json.dumps(list(input_size)),
        "color_order": COLOR_ORDER,
        "normalization": json.dumps({"scale": SCALE, "offset": OFFSET}),
        "changed_class": str(changed_class),
        "config": config_json,
        "source_sha256": source_sha256,
        "precision": precision,
    }
    return {PREFIX + k: v for k, v in values.items()}


def set_metadata_props(model, props: dict[str, str]) -> None:
    """Make ``props`` the metadata_props of the ONNX ModelProto ``model`` (the one writer of them).
    A content digest among them is dropped: it belongs to the file it was read from, and writing
    the model seals it anew (rtd_edge/model/digest.py)."""
    del model.metadata_props[:]
    for key, value in props.items():
        if key != DIGEST_KEY:
            model.metadata_props.add(key=key, value=value)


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
    inputs=INPUT_NAMES,
    output=OUTPUT_NAME,
    input_size=INPUT_SIZE,
    color_order=COLOR_ORDER,
    scale=SCALE,
    offset=OFFSET,
    changed_class=CHANGED_CLASS,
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

    missing = [PREFIX + key for key in REQUIRED_KEYS if PREFIX + key not in metadata]
    if missing:
        raise fail(f"not an rtd-edge model: metadata lacks {', '.join(missing)} (export it with rtd-edge export)")

    def value(key: str) -> str:
        text = metadata[PREFIX + key]
        if len(text) > MAX_VALUE_CHARS:
            raise fail(f"metadata {PREFIX}{key} is longer than {MAX_VALUE_CHARS} characters")
        return text

    def json_value(key: str):
        try:
            return json.loads(value(key))
        except (json.JSONDecodeError, RecursionError):  # RecursionError: nested deeper than Python's stack
            raise fail(f"metadata {PREFIX}{key} is not JSON: {value(key)[:80]!r}") from None

    if value("format") != FORMAT_VERSION:
        raise fail(f"contract format {value('format')!r} is not supported "
                   f"(this runtime reads {FORMAT_VERSION!r})")

    inputs = json_value("inputs")
    if not (isinstance(inputs, list) and len(inputs) == 2 and all(isinstance(n, str) for n in inputs)):
        raise fail(f"metadata {PREFIX}inputs must list two input names, got {value('inputs')[:80]!r}")
    size = json_value("input_size")
    if not (isinstance(size, list) and len(size) == 2 and all(is_whole_number(n, 1, MAX_INPUT_SIDE) for n in size)):
        raise fail(f"metadata {PREFIX}input_size must be [height, width] of 1 to {MAX_INPUT_SIDE} "
                   f"pixels, got {value('input_size')[:80]!r}")
    norm = json_value("normalization")
    if not (isinstance(norm, dict) and all(_is_number(norm.get(k)) for k in ("scale", "offset"))):
        raise fail(f"metadata {PREFIX}normalization must hold numbers scale and offset "
                   f"(finite, at most {MAX_NORMALIZATION:g} in size), got {value('normalization')[:80]!r}")
    color_order = value("color_order")
    if color_order not in COLOR_ORDERS:
        raise fail(f"colour order {color_order!r} is not supported (expected one of {', '.join(COLOR_ORDERS)})")
    if value("changed_class") not in ("0", "1"):
        raise fail(f"metadata {PREFIX}changed_class must be 0 or 1, got {value('changed_class')!r}")

    info = ModelInfo(
        inputs=(inputs[0], inputs[1]),
        output=value("output"),
        input_size=(size[0], size[1]),
        color_order=color_order,
        scale=float(norm["scale"]),
        offset=float(norm["offset"]),
        changed_class=int(value("changed_class")),
        precision=value("precision") if PREFIX + "precision" in metadata else "float32",
    )
    _check_graph(info, graph_inputs, graph_outputs, fail)
    return info


def _is_number(x) -> bool:
    """Not bool; ``abs(x) <= limit`` is false for NaN and infinities, and exact for huge JSON integers."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) <= MAX_NORMALIZATION


def _check_graph(info: ModelInfo, graph_inputs, graph_outputs, fail) -> None:
    """The metadata must describe this graph: same names, float inputs of [1, 3, H, W], 2-class [1, 2, H, W]
    output, every dimension fixed. A symbolic one would let the graph decide the logits' size only when it
    runs, after the backend has allocated them (a few hundred bytes of graph can ask for gigabytes)."""
    by_name = {spec.name: spec for spec in graph_inputs}
    if sorted(by_name) != sorted(info.inputs):
        raise fail(f"graph inputs {sorted(by_name)} do not match the metadata's {list(info.inputs)}")
    for name in info.inputs:
        spec = by_name[name]
        if spec.type != "tensor(float)":
            raise fail(f"input {name!r} is {spec.type}, expected tensor(float)")
        if not _shape_fits(spec.shape, (1, 3, *info.input_size)):
            height, width = info.input_size
            raise fail(f"input {name!r} has shape {shown_shape(spec.shape)}, expected [1, 3, {height}, {width}]"
                       f"{_fixed(spec.shape)}")
    outputs = {spec.name: spec for spec in graph_outputs}
    if info.output not in outputs:
        raise fail(f"graph has no output {info.output!r} (it has {sorted(outputs)})")
    shape = outputs[info.output].shape
    height, width = info.input_size
    if not _shape_fits(shape, (1, 2, height, width)):   # as the backend infers it from the inputs
        raise fail(f"output {info.output!r} has shape {shown_shape(shape)}, expected [1, 2, {height}, {width}] logits "
                   f"(two classes at the input size{_fixed(shape)})")


def shown_shape(shape: Sequence[int | str | None]) -> str:
    """A shape as the errors give it, a symbolic dimension as ? (onnxruntime names it, OpenVINO does not)."""
    return "[" + ", ".join(str(d) if isinstance(d, int) else "?" for d in shape) + "]"


def _fixed(shape: Sequence[int | str | None]) -> str:
    """What an error adds for a shape with a symbolic dimension."""
    return "" if all(isinstance(d, int) for d in shape) else ", every dimension fixed"


def _shape_fits(shape: Sequence[int | str | None], expected: Sequence[int]) -> bool:
    """Every dimension fixed and equal: a symbolic one (a string or None) fits no size."""
    return tuple(shape) == tuple(expected) and all(isinstance(d, int) for d in shape)
