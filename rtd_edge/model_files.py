"""What kind of model file a path holds, told from its bytes rather than its name.

A user may pass an ONNX model where a checkpoint is expected (or the other way round), or a
file of neither kind under either suffix. Each loader asks ``model_kind`` first, so the one
line it prints calls the file by what it is instead of by the way its own parser failed.
Torch-free: reads a few bytes, and for ONNX walks the top level of the protobuf.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rtd_edge.errors import InputError
from rtd_edge.inputs import open_regular_file, regular_file

ONNX = "an ONNX model"
CHECKPOINT = "a PyTorch checkpoint"

# ModelProto's field numbers (onnx.proto): ir_version and graph are in every model; and
# OperatorSetIdProto's, an opset_import entry's.
_IR_VERSION, _GRAPH, _OPSET_IMPORT = 1, 7, 8
_DOMAIN, _VERSION = 1, 2
_METADATA_PROPS, _KEY, _VALUE = 14, 1, 2       # ModelProto.metadata_props: StringStringEntryProto
_GRAPH_INPUT, _GRAPH_OUTPUT = 11, 12           # GraphProto.input, .output: ValueInfoProto
_NAME, _TYPE, _TENSOR_TYPE, _ELEM_TYPE, _SHAPE = 1, 2, 1, 1, 2   # ValueInfoProto -> TypeProto -> Tensor
_DIM, _DIM_VALUE, _DIM_PARAM = 1, 1, 2         # TensorShapeProto.dim: Dimension
_GRAPH_INITIALIZER = 5                         # GraphProto.initializer: TensorProto
_TENSOR_DIMS, _TENSOR_DATA_TYPE, _TENSOR_NAME, _TENSOR_RAW_DATA = 1, 2, 8, 9
_ELEMENT_TYPES = {1: "float", 2: "uint8", 3: "int8", 6: "int32", 7: "int64", 9: "bool", 10: "float16",
                  11: "double", 16: "bfloat16"}   # TensorProto.DataType, as onnxruntime names them
_PICKLE_PROTOCOL = b"\x80"          # pickle protocol 2 and up: the legacy torch.save format
_ZIP = b"PK\x03\x04"                 # torch.save's zip format holds ARCHIVE/data.pkl
# A bundle's weight map (rtd_edge/bundle_weights.py): JSON whose first entry names this format.
WEIGHT_MAP_FORMAT = "rtd-edge-weight-map/1"
_WEIGHT_MAP_HEAD = f'"format": "{WEIGHT_MAP_FORMAT}"'.encode()
WEIGHTS_SUFFIX = ".weights.json"
_VARINT, _FIXED64, _LENGTH_DELIMITED, _FIXED32 = 0, 1, 2, 5

# The bundled models by name: each a file stem inside the rtd_edge package (STEM.onnx and its
# goal-caching graphs; STEM.weights.json, the map that rebuilds its checkpoint from them). Every
# --model and open_detector takes these names; DEFAULT_MODEL_NAME is what runs without one
# (README: "Models").
BUNDLED_MODELS = {"small": "models/small", "paper": "models/default"}
DEFAULT_MODEL_NAME = "small"


def bundled_model_path(name: str, suffix: str = ".onnx") -> Path:
    """The bundled model ``name``'s file (``suffix`` .onnx, or WEIGHTS_SUFFIX for its checkpoint)."""
    resource = resources.files("rtd_edge").joinpath(*(BUNDLED_MODELS[name] + suffix).split("/"))
    if not resource.is_file():
        what = "weights" if suffix == WEIGHTS_SUFFIX else "model"
        raise InputError(f"the bundled {name} {what} ({BUNDLED_MODELS[name]}{suffix}) is not in this install; pass --model M")
    return Path(str(resource))


def default_model_path() -> Path:
    """The bundled model that ``open_detector()`` and every command without --model use."""
    return bundled_model_path(DEFAULT_MODEL_NAME)


def bundled_models() -> dict[str, Path]:
    """The bundled models this install holds, name -> ONNX file, the default first."""
    names = sorted(BUNDLED_MODELS, key=lambda name: name != DEFAULT_MODEL_NAME)
    found = {}
    for name in names:
        try:
            found[name] = bundled_model_path(name)
        except InputError:
            pass
    return found


def model_path(value: str | os.PathLike, suffix: str = ".onnx") -> Path:
    """What a --model (or checkpoint) argument names: a bundled model by name (small, paper: its
    ``suffix`` file), else a path. A file called like a bundled model is ./NAME."""
    if isinstance(value, str) and value in BUNDLED_MODELS:
        return bundled_model_path(value, suffix)
    return Path(value)


def checkpoint_path(value: str | os.PathLike) -> Path:
    """A checkpoint argument (export CKPT, train --init): a bundled model's weight map by name, else a path."""
    return model_path(value, WEIGHTS_SUFFIX)


def weight_map_path(pair_graph: str | os.PathLike) -> Path:
    """NAME.weights.json beside a bundle's pair graph NAME.onnx."""
    return Path(pair_graph).with_suffix(WEIGHTS_SUFFIX)


def pair_graph_path(weight_map: str | os.PathLike) -> Path:
    """NAME.onnx beside a bundle's weight map NAME.weights.json: ``weight_map_path``'s inverse."""
    weight_map = Path(weight_map)
    return weight_map.with_name(weight_map.name.removesuffix(WEIGHTS_SUFFIX) + ".onnx")


def bundled_name(path: Path) -> str | None:
    """The name of the bundled model whose file ``path`` is, if it is one."""
    for name in BUNDLED_MODELS:
        for suffix in (".onnx", WEIGHTS_SUFFIX):
            try:
                if path.resolve() == bundled_model_path(name, suffix).resolve():
                    return name
            except InputError:
                continue
    return None


def files_read_by(model: Path | None) -> list[Path]:
    """The files opening ``model`` reads (None: the bundled one), to keep outputs off them: the
    model, and beside an ONNX model its goal-caching graphs."""
    from rtd_edge.contract import goal_cache_paths

    if model is None:
        try:
            model = default_model_path()
        except InputError:   # opening it says so, in its turn
            return []
    if not model.is_file() or model_kind(model) == CHECKPOINT:
        return [model]
    return [model, *goal_cache_paths(model)]


def model_kind(path: str | os.PathLike) -> str | None:
    """ONNX, CHECKPOINT or None (neither, or unreadable) for an existing file."""
    try:
        with open_regular_file(path, "model file") as f:
            head = f.read(4)
            if head.startswith(_PICKLE_PROTOCOL):
                return CHECKPOINT
            if head.startswith(b"{"):
                f.seek(0)
                return CHECKPOINT if _WEIGHT_MAP_HEAD in f.read(64) else None
            if head == _ZIP:
                return CHECKPOINT if _is_torch_zip(path) else None
            f.seek(0)
            return ONNX if _is_onnx(f, os.fstat(f.fileno()).st_size) else None
    except (OSError, InputError):   # missing, unreadable or not a regular file: no kind
        return None


def refuse_other_kind(path: str | os.PathLike, wanted: str, hint: str = "") -> None:
    """InputError when ``path`` is recognisably the other kind of model file than ``wanted``.

    A file of neither kind passes: the loader then says why it cannot read it.
    """
    kind = model_kind(path)
    if kind is not None and kind != wanted:
        raise InputError(f"{path}: is {kind}, not {wanted}{hint}")


def check_model_file(path: str | os.PathLike) -> Path:
    return regular_file(path, "model file")


def require_model(path: str | os.PathLike) -> str:
    """The kind of ``path``, where either kind will do; InputError naming the file otherwise."""
    path = check_model_file(path)
    kind = model_kind(path)
    if kind is None:
        empty = "empty file, " if path.stat().st_size == 0 else "is "
        raise InputError(f"{path}: {empty}neither {ONNX} nor {CHECKPOINT}")
    return kind


def is_weight_map(path: str | os.PathLike) -> bool:
    """Whether ``path`` (a checkpoint by model_kind) is a bundle's weight map rather than a torch file."""
    with open_regular_file(path, "checkpoint file") as f:
        head = f.read(64)
    return head.startswith(b"{") and _WEIGHT_MAP_HEAD in head


def _is_torch_zip(path: str | os.PathLike) -> bool:
    try:
        with zipfile.ZipFile(path) as archive:
            return any(name.endswith("/data.pkl") or name == "data.pkl" for name in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def onnx_opsets(path: str | os.PathLike) -> dict[str, int]:
    """The operator sets an ONNX model imports, domain ("" for the default one) -> version."""
    opsets = {}
    with open(path, "rb") as f:
        for field, payload, _ in protobuf_fields(f, os.fstat(f.fileno()).st_size, read=(_OPSET_IMPORT,)):
            if field == _OPSET_IMPORT:
                entry = message_fields(payload, (_DOMAIN,))
                opsets[entry.get(_DOMAIN, b"").decode("utf-8", "replace")] = entry.get(_VERSION, 0)
    return opsets


@dataclass(frozen=True)
class GraphArg:
    """A graph input or output as the ONNX file declares it (the fields of onnxruntime's NodeArg)."""

    name: str
    type: str                                  # "tensor(float)", ...
    shape: tuple[int | str | None, ...]        # a symbolic dimension by its name, an unnamed one None


def onnx_interface(path: str | os.PathLike) -> tuple[dict[str, str], list[GraphArg], list[GraphArg]]:
    """(metadata_props, graph inputs, graph outputs) of an ONNX model, parsed from its protobuf without
    a session: the graph's nodes and weights are skipped unread. ValueError where the bytes are not an
    ONNX model's."""
    metadata, inputs, outputs = {}, [], []
    with open(path, "rb") as f:
        for field, payload, start in protobuf_fields(f, os.fstat(f.fileno()).st_size, read=(_METADATA_PROPS,)):
            if field == _METADATA_PROPS:
                entry = message_fields(payload, (_KEY, _VALUE))
                metadata[entry.get(_KEY, b"").decode()] = entry.get(_VALUE, b"").decode()
            elif field == _GRAPH:
                for graph_field, value in _graph_fields(f, start, read=(_GRAPH_INPUT, _GRAPH_OUTPUT)):
                    if graph_field in (_GRAPH_INPUT, _GRAPH_OUTPUT):
                        (inputs if graph_field == _GRAPH_INPUT else outputs).append(_graph_arg(value))
    return metadata, inputs, outputs


def _graph_fields(f, start: int, read: tuple[int, ...]):
    """(field number, value) of the GraphProto whose tag is at ``start`` (the fields in ``read`` as bytes);
    the file is left where it was, after the graph."""
    end = f.tell()
    f.seek(start)
    _read_varint(f)                                  # the tag, then the graph's length
    graph_end = _read_varint(f) + f.tell()
    for field, value, _ in protobuf_fields(f, graph_end, read=read):
        yield field, value
    f.seek(end)


@dataclass(frozen=True)
class Initializer:
    """One of a graph's weights as the file stores it: raw little-endian bytes of ``dtype``."""

    name: str
    dtype: str                                 # as _ELEMENT_TYPES names it: "float16", "float", ...
    shape: tuple[int, ...]
    raw: bytes


def onnx_initializers(path: str | os.PathLike) -> dict[str, Initializer]:
    """The initializers of an ONNX model that stores them as raw_data (as rtd-edge's exports do), by name,
    parsed from its protobuf without the onnx package; ValueError for one stored any other way."""
    found = {}
    with open(path, "rb") as f:
        for field, _, start in protobuf_fields(f, os.fstat(f.fileno()).st_size):
            if field == _GRAPH:
                for graph_field, value in _graph_fields(f, start, read=(_GRAPH_INITIALIZER,)):
                    if graph_field == _GRAPH_INITIALIZER:
                        tensor = _initializer(value)
                        found[tensor.name] = tensor
    return found


def _initializer(payload: bytes) -> Initializer:
    """A TensorProto with raw_data; its dims as repeated varints or packed."""
    dims, fields = [], {}
    for field, value, _ in protobuf_fields(io.BytesIO(payload), len(payload),
                                           read=(_TENSOR_DIMS, _TENSOR_NAME, _TENSOR_RAW_DATA)):
        if field == _TENSOR_DIMS:
            dims.extend([value] if isinstance(value, int) else _packed_varints(value))
        else:
            fields[field] = value
    name = (fields.get(_TENSOR_NAME) or b"").decode()
    if _TENSOR_RAW_DATA not in fields:
        raise ValueError(f"initializer {name!r} is not stored as raw_data")
    dtype = _ELEMENT_TYPES.get(fields.get(_TENSOR_DATA_TYPE), "unknown")
    return Initializer(name, dtype, tuple(dims), fields[_TENSOR_RAW_DATA])


def _packed_varints(payload: bytes) -> list[int]:
    stream, values = io.BytesIO(payload), []
    while stream.tell() < len(payload):
        values.append(_read_varint(stream))
    return values


def message_fields(payload: bytes, read: tuple[int, ...] = ()) -> dict[int, int | bytes | None]:
    """The fields of one embedded message (bytes of those in ``read``), the last of each number (as
    protobuf merges them)."""
    return {k: v for k, v, _ in protobuf_fields(io.BytesIO(payload), len(payload), read=read)}


def _graph_arg(payload: bytes) -> GraphArg:
    """A ValueInfoProto: name, and the element type and shape of a tensor type."""
    fields = message_fields(payload, (_NAME, _TYPE))
    tensor = message_fields(message_fields(fields.get(_TYPE) or b"", (_TENSOR_TYPE,)).get(_TENSOR_TYPE) or b"",
                      (_SHAPE,))
    shape, dims = [], tensor.get(_SHAPE) or b""
    for field, dim, _ in protobuf_fields(io.BytesIO(dims), len(dims), read=(_DIM,)):
        if field == _DIM:
            value = message_fields(dim, (_DIM_PARAM,))
            shape.append(value[_DIM_VALUE] if _DIM_VALUE in value else
                         value[_DIM_PARAM].decode() if _DIM_PARAM in value else None)
    element = _ELEMENT_TYPES.get(tensor.get(_ELEM_TYPE), "unknown")
    return GraphArg((fields.get(_NAME) or b"").decode(), f"tensor({element})", tuple(shape))


def _is_onnx(f, size: int) -> bool:
    """Whether the file parses, at its top level, as protobuf fields ending exactly at EOF, ir_version and graph among them."""
    try:
        seen = {field for field, _, _ in protobuf_fields(f, size)}
    except ValueError:
        return False
    return {_IR_VERSION, _GRAPH} <= seen


def protobuf_fields(f, size: int, read: tuple[int, ...] = ()):
    """(field number, value, offset of its tag) of each top-level protobuf field: varints as int, the bytes
    of length-delimited fields listed in ``read``, None for others (skipped unread). ValueError where the
    bytes are not protobuf."""
    while f.tell() < size:
        start = f.tell()
        tag = _read_varint(f)
        field, wire_type = tag >> 3, tag & 7
        if field == 0:
            raise ValueError("field number 0")
        if wire_type == _VARINT:
            yield field, _read_varint(f), start
        elif wire_type == _LENGTH_DELIMITED:
            length = _read_varint(f)
            if f.tell() + length > size:
                raise ValueError("field runs past the end")
            if field in read:
                yield field, f.read(length), start
            else:
                f.seek(length, os.SEEK_CUR)
                yield field, None, start
        elif wire_type in (_FIXED64, _FIXED32):
            f.seek(8 if wire_type == _FIXED64 else 4, os.SEEK_CUR)
            yield field, None, start
        else:
            raise ValueError(f"wire type {wire_type}")
    if f.tell() != size:
        raise ValueError("fields run past the end")


def _read_varint(f) -> int:
    value = 0
    for shift in range(0, 64, 7):
        byte = f.read(1)
        if not byte:
            raise ValueError("truncated varint")
        value |= (byte[0] & 0x7F) << shift
        if byte[0] < 0x80:
            return value
    raise ValueError("varint longer than 64 bits")


def length_delimited(field: int, payload: bytes) -> bytes:
    """One length-delimited protobuf field (an embedded message, string or bytes), encoded."""
    return varint(field << 3 | _LENGTH_DELIMITED) + varint(len(payload)) + payload


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)
