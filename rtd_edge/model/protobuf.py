"""ONNX files read (and a few fields written) at the protobuf level, without the onnx package or a session.

The runtime must describe a model (its contract, its interface, its weights) before, or instead of,
opening it, and it ships without onnx: these walk the file's fields, skipping what they do not need
unread. The field numbers are onnx.proto's.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass

# ModelProto's field numbers (onnx.proto): ir_version and graph are in every model; and
# OperatorSetIdProto's, an opset_import entry's.
IR_VERSION, GRAPH, OPSET_IMPORT = 1, 7, 8
DOMAIN, VERSION = 1, 2
METADATA_PROPS, KEY, VALUE = 14, 1, 2          # ModelProto.metadata_props: StringStringEntryProto
GRAPH_INPUT, GRAPH_OUTPUT = 11, 12             # GraphProto.input, .output: ValueInfoProto
NAME, TYPE, TENSOR_TYPE, ELEM_TYPE, SHAPE = 1, 2, 1, 1, 2   # ValueInfoProto -> TypeProto -> Tensor
DIM, DIM_VALUE, DIM_PARAM = 1, 1, 2            # TensorShapeProto.dim: Dimension
GRAPH_INITIALIZER = 5                          # GraphProto.initializer: TensorProto
TENSOR_DIMS, TENSOR_DATA_TYPE, TENSOR_NAME, TENSOR_RAW_DATA = 1, 2, 8, 9
TENSOR_EXTERNAL_DATA, TENSOR_DATA_LOCATION, EXTERNAL = 13, 14, 1   # TensorProto: data in a file it names
# TensorProto's typed value fields, packed, for tensors stored without raw_data (the values of each type in one)
TENSOR_FLOAT_DATA, TENSOR_INT32_DATA, TENSOR_INT64_DATA, TENSOR_DOUBLE_DATA = 4, 5, 7, 10
GRAPH_NODE, GRAPH_SPARSE_INITIALIZER = 1, 15   # GraphProto.node: NodeProto; .sparse_initializer: SparseTensorProto
SPARSE_VALUES, SPARSE_DIMS = 1, 3              # SparseTensorProto: its values (a TensorProto, named), its dense dims
NODE_INPUT, NODE_OUTPUT, NODE_NAME, NODE_OP_TYPE, NODE_ATTRIBUTE, NODE_DOMAIN = 1, 2, 3, 4, 5, 7   # NodeProto
# AttributeProto's fields (i, s, t, g: one int, string, tensor, graph), and its AttributeType's values
ATTR_NAME, ATTR_I, ATTR_S, ATTR_T, ATTR_G, ATTR_FLOATS, ATTR_INTS, ATTR_TYPE = 1, 3, 4, 5, 6, 7, 8, 20
INT_ATTR, STRING_ATTR, TENSOR_ATTR, GRAPH_ATTR, FLOATS_ATTR, INTS_ATTR = 2, 3, 4, 5, 6, 7
ELEMENT_TYPES = {1: "float", 2: "uint8", 3: "int8", 6: "int32", 7: "int64", 9: "bool", 10: "float16",
                 11: "double", 16: "bfloat16"}   # TensorProto.DataType, as onnxruntime names them
VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5   # wire types


def onnx_opsets(path: str | os.PathLike) -> dict[str, int]:
    """The operator sets an ONNX model imports, domain ("" for the default one) -> version."""
    opsets = {}
    with open(path, "rb") as f:
        for field, payload, _ in protobuf_fields(f, os.fstat(f.fileno()).st_size, read=(OPSET_IMPORT,)):
            if field == OPSET_IMPORT:
                entry = message_fields(payload, (DOMAIN,))
                opsets[entry.get(DOMAIN, b"").decode("utf-8", "replace")] = entry.get(VERSION, 0)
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
        for field, payload, start in protobuf_fields(f, os.fstat(f.fileno()).st_size, read=(METADATA_PROPS,)):
            if field == METADATA_PROPS:
                entry = message_fields(payload, (KEY, VALUE))
                metadata[entry.get(KEY, b"").decode()] = entry.get(VALUE, b"").decode()
            elif field == GRAPH:
                for graph_field, value in _graph_fields(f, start, read=(GRAPH_INPUT, GRAPH_OUTPUT)):
                    if graph_field in (GRAPH_INPUT, GRAPH_OUTPUT):
                        (inputs if graph_field == GRAPH_INPUT else outputs).append(graph_arg(value))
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
    dtype: str                                 # as ELEMENT_TYPES names it: "float16", "float", ...
    shape: tuple[int, ...]
    raw: bytes


def onnx_initializers(path: str | os.PathLike) -> dict[str, Initializer]:
    """The initializers of an ONNX model that stores them as raw_data (as rtd-edge's exports do), by name,
    parsed from its protobuf without the onnx package; ValueError for one stored any other way."""
    found = {}
    with open(path, "rb") as f:
        for field, _, start in protobuf_fields(f, os.fstat(f.fileno()).st_size):
            if field == GRAPH:
                for graph_field, value in _graph_fields(f, start, read=(GRAPH_INITIALIZER,)):
                    if graph_field == GRAPH_INITIALIZER:
                        tensor = _initializer(value)
                        found[tensor.name] = tensor
    return found


def _initializer(payload: bytes) -> Initializer:
    """A TensorProto with raw_data; its dims as repeated varints or packed."""
    dims, fields = [], {}
    for field, value, _ in protobuf_fields(io.BytesIO(payload), len(payload),
                                           read=(TENSOR_DIMS, TENSOR_NAME, TENSOR_RAW_DATA)):
        if field == TENSOR_DIMS:
            dims.extend([value] if isinstance(value, int) else packed_varints(value))
        else:
            fields[field] = value
    name = (fields.get(TENSOR_NAME) or b"").decode()
    if TENSOR_RAW_DATA not in fields:
        raise ValueError(f"initializer {name!r} is not stored as raw_data")
    dtype = ELEMENT_TYPES.get(fields.get(TENSOR_DATA_TYPE), "unknown")
    return Initializer(name, dtype, tuple(dims), fields[TENSOR_RAW_DATA])


# Where a TensorProto may lie in a model (onnx.proto): message -> {field number: the message that field holds}.
# Nodes hold tensors in attributes (Constant), and graphs in attributes (If, Loop, Scan), which hold their own.
_TENSOR_HOLDERS = {
    "model": {GRAPH: "graph", 20: "training", 25: "function"},   # training_info, functions
    "training": {1: "graph", 2: "graph"},                        # initialization, algorithm
    "function": {7: "node"},
    "graph": {GRAPH_NODE: "node", GRAPH_INITIALIZER: "tensor", GRAPH_SPARSE_INITIALIZER: "sparse"},
    "node": {NODE_ATTRIBUTE: "attribute"},
    "attribute": {ATTR_T: "tensor", ATTR_G: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {SPARSE_VALUES: "tensor", 2: "tensor"},            # values, indices
}


def external_tensor(data: bytes) -> str | None:
    """The name of a tensor that the serialized ModelProto ``data`` stores as external data (an initializer,
    a Constant's value, one in a subgraph or a function), None where it holds them all. Walked without
    recursion, so no nesting depth makes it fail; ValueError where the bytes are not protobuf."""
    f = io.BytesIO(data)
    pending = [("model", 0, len(data))]
    while pending:
        kind, start, end = pending.pop()
        f.seek(start)
        for field, value, tag_at in protobuf_fields(f, end):
            if kind == "tensor":
                if field == TENSOR_EXTERNAL_DATA or (field == TENSOR_DATA_LOCATION and value == EXTERNAL):
                    return _tensor_name(data[start:end])
            elif field in _TENSOR_HOLDERS[kind] and value is None:   # a length-delimited field, skipped unread
                pending.append((_TENSOR_HOLDERS[kind][field], *_payload_span(f, tag_at)))
    return None


def _tensor_name(payload: bytes) -> str:
    return (message_fields(payload, (TENSOR_NAME,)).get(TENSOR_NAME) or b"").decode("utf-8", "replace")


def _payload_span(f, tag_at: int) -> tuple[int, int]:
    """(start, end) of the payload of the length-delimited field whose tag is at ``tag_at``; ``f`` is left at
    its end, where it was."""
    f.seek(tag_at)
    _read_varint(f)
    length = _read_varint(f)
    start = f.tell()
    f.seek(start + length)
    return start, start + length


def int64(value: int) -> int:
    """An int64 field's value: protobuf writes a negative one as its two's complement in 64 bits."""
    return value - (1 << 64) if value >= 1 << 63 else value


def packed_varints(payload: bytes) -> list[int]:
    stream, values = io.BytesIO(payload), []
    while stream.tell() < len(payload):
        values.append(_read_varint(stream))
    return values


def message_fields(payload: bytes, read: tuple[int, ...] = ()) -> dict[int, int | bytes | None]:
    """The fields of one embedded message (bytes of those in ``read``), the last of each number (as
    protobuf merges them)."""
    return {k: v for k, v, _ in protobuf_fields(io.BytesIO(payload), len(payload), read=read)}


def graph_arg(payload: bytes) -> GraphArg:
    """A ValueInfoProto: name, and the element type and shape of a tensor type. ValueError where a field has
    another wire type than onnx.proto's (a crafted file: every reader of it then refuses it in one line)."""
    embedded = length_delimited_value
    fields = message_fields(payload, (NAME, TYPE))
    tensor = message_fields(embedded(message_fields(embedded(fields.get(TYPE)), (TENSOR_TYPE,)).get(TENSOR_TYPE)),
                            (SHAPE,))
    shape, dims = [], embedded(tensor.get(SHAPE))
    for field, dim, _ in protobuf_fields(io.BytesIO(dims), len(dims), read=(DIM,)):
        if field == DIM:
            value = message_fields(embedded(dim), (DIM_PARAM,))
            shape.append(varint_value(value[DIM_VALUE]) if DIM_VALUE in value else
                         embedded(value[DIM_PARAM]).decode("utf-8", "replace") if DIM_PARAM in value else None)
    element = ELEMENT_TYPES.get(tensor.get(ELEM_TYPE), "unknown")
    return GraphArg(embedded(fields.get(NAME)).decode("utf-8", "replace"), f"tensor({element})", tuple(shape))


def length_delimited_value(value: bytes | memoryview | None) -> bytes | memoryview:
    """A field that must be length-delimited (a message, bytes or a string), as a reader gave it; b"" where it is
    absent. ValueError where it was a number: a crafted file, which every reader then refuses in one line."""
    if value is None:
        return b""
    if not isinstance(value, (bytes, memoryview)):
        raise ValueError("a message or string field of another wire type")
    return value


def varint_value(value) -> int:
    """A field that must be a varint; ValueError where it was length-delimited or fixed."""
    if not isinstance(value, int):
        raise ValueError("a number field of another wire type")
    return value


def is_onnx(f, size: int) -> bool:
    """Whether the file parses, at its top level, as protobuf fields ending exactly at EOF, ir_version and graph
    among them."""
    try:
        seen = {field for field, _, _ in protobuf_fields(f, size)}
    except ValueError:
        return False
    return {IR_VERSION, GRAPH} <= seen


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
        if wire_type == VARINT:
            yield field, _read_varint(f), start
        elif wire_type == LENGTH_DELIMITED:
            length = _read_varint(f)
            if f.tell() + length > size:
                raise ValueError("field runs past the end")
            if field in read:
                yield field, f.read(length), start
            else:
                f.seek(length, os.SEEK_CUR)
                yield field, None, start
        elif wire_type in (FIXED64, FIXED32):
            f.seek(8 if wire_type == FIXED64 else 4, os.SEEK_CUR)
            yield field, None, start
        else:
            raise ValueError(f"wire type {wire_type}")
    if f.tell() != size:
        raise ValueError("fields run past the end")


def view_fields(view: memoryview) -> list[tuple[int, int | memoryview]]:
    """(field number, value) of each field of the protobuf message ``view``: varints as int, every other field as
    a memoryview of its payload (a fixed one's 4 or 8 bytes), sliced, not copied. Over a mapped file, so a weight's
    bytes are read from the disk only where a caller reads them; and about twice as fast as protobuf_fields on the
    thousands of small messages of a graph's nodes. ValueError where the bytes are not protobuf."""
    fields, at, end = [], 0, len(view)
    try:
        while at < end:
            tag, at = _varint_at(view, at)
            number, wire_type = tag >> 3, tag & 7
            if number == 0:
                raise ValueError("field number 0")
            if wire_type == VARINT:
                value, at = _varint_at(view, at)
            else:
                if wire_type == LENGTH_DELIMITED:
                    length, at = _varint_at(view, at)
                elif wire_type in (FIXED64, FIXED32):
                    length = 8 if wire_type == FIXED64 else 4
                else:
                    raise ValueError(f"wire type {wire_type}")
                if at + length > end:
                    raise ValueError("field runs past the end")
                value, at = view[at:at + length], at + length
            fields.append((number, value))
    except IndexError:
        raise ValueError("truncated varint") from None
    return fields


def _varint_at(view: memoryview, at: int) -> tuple[int, int]:
    """(the varint at offset ``at`` of ``view``, the offset after it); IndexError where it runs past the end."""
    byte = view[at]
    if byte < 0x80:   # most are: field tags, lengths, small numbers
        return byte, at + 1
    value = 0
    for shift in range(0, 64, 7):
        byte = view[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, at
    raise ValueError("varint longer than 64 bits")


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
    return varint(field << 3 | LENGTH_DELIMITED) + varint(len(payload)) + payload


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)
